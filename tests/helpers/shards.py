"""Small shard sets written for tests: random-but-valid fisheye samples, and reading a recipe's output."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from egopose_pl.camera import synthetic_equidistant_camera
from egopose_pl.data.recipe_runner import ShardWriter
from egopose_pl.data.sample import Sample, decode, make_meta
from egopose_pl.data.shards import expand_paths, iter_raw_samples
from egopose_pl.skeleton import HEATMAP_TO_POSE


def write_fisheye_shards(directory, n_shards: int = 2, per_shard: int = 4, size: int = 64, prefix: str = "s",
                         image: bool = True, pose3d: bool = True, source: str = "synthetic", seed: int = 0):
    """Write n_shards x per_shard random-but-valid fisheye Samples (equidistant size x size lens, 3D
    joints inside a 75-degree cone, kp2d their projection, a grey image inside the image circle).
    Returns (shard paths, keys in shard order)."""
    rng = np.random.default_rng(seed)
    cam = synthetic_equidistant_camera(size, 190.0)
    yy, xx = np.mgrid[:size, :size]
    circle = np.hypot(xx - cam.cx, yy - cam.cy) <= size / 2 - 1
    keys = []
    writer = ShardWriter(directory, prefix, max_count=per_shard)
    for n in range(n_shards * per_shard):
        theta = rng.uniform(0, math.radians(75), 16)
        phi = rng.uniform(0, 2 * math.pi, 16)
        dist = rng.uniform(0.2, 1.5, 16)
        p3 = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)],
                       -1) * dist[:, None]
        p3 = p3.astype(np.float32)
        uv = cam.project(p3[HEATMAP_TO_POSE].astype(np.float64))
        kp = np.concatenate([uv, np.full((15, 1), 2.0)], -1).astype(np.float32)
        img = None
        if image:
            img = np.zeros((size, size, 3), np.uint8)
            img[circle] = rng.integers(60, 200, 3).astype(np.uint8)
        key = f"{prefix}{n // per_shard:02d}x{n % per_shard:04d}"
        keys.append(key)
        writer.write(Sample(key=key, kp2d=kp, meta=make_meta(source, "train", cam, frame=n, action="Talking",
                                                              action_category=3),
                            image=img, pose3d=p3 if pose3d else None))
    names = writer.close()
    return [str(Path(directory) / name) for name in sorted(names)], keys


def read_all(out) -> dict:
    """Every sample of the shards under `out` (a recipe's output folder), decoded, by key (each key once)."""
    samples = {}
    for shard in expand_paths([str(out)]):
        for raw in iter_raw_samples(shard):
            s = decode(raw, shard)
            assert s.key not in samples
            samples[s.key] = s
    return samples
