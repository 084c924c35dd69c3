"""Inference: the image -> 3D pose model from checkpoints, `egopose infer`, `egopose export`, stored heatmaps
(`egopose heatmaps`), the prediction writer."""
