"""Synthetic egocentric shards: `python data_recipes/synthetic.py --out DIR --subjects N --frames-per-subject N`.
See egopose_pl.recipes.synthetic for the options."""
from egopose_pl.recipes.synthetic import main

raise SystemExit(main())
