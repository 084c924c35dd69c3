"""Data recipes as importable modules (the scripts in data_recipes/ are thin wrappers around them)."""
