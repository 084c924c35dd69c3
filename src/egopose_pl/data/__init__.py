"""Data: the sample and shard format, sources and training streams, augmentation, batching, the
datamodule, the recipe runner and synthetic data."""
