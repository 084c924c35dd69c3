"""Shared pytest fixtures."""


# -- make_fisheye_shards (datamodule / augmentation tests) ------------------------------------------
import math as _math

import numpy as _np
import pytest as _pytest


def write_fisheye_shards(directory, n_shards: int = 2, per_shard: int = 4, size: int = 64, prefix: str = "s",
                         image: bool = True, pose3d: bool = True, source: str = "synthetic", seed: int = 0):
    """Write n_shards x per_shard random-but-valid fisheye Samples (equidistant size x size lens, 3D
    joints inside a 75-degree cone, kp2d their projection, a grey image inside the image circle).
    Returns (shard paths, keys in shard order)."""
    from egopose_pl.camera import synthetic_equidistant_camera
    from egopose_pl.data.sample import Sample, make_meta
    from egopose_pl.data.shards import ShardWriter
    from egopose_pl.skeleton import HEATMAP_TO_POSE

    rng = _np.random.default_rng(seed)
    cam = synthetic_equidistant_camera(size, 190.0)
    yy, xx = _np.mgrid[:size, :size]
    circle = _np.hypot(xx - cam.cx, yy - cam.cy) <= size / 2 - 1
    keys = []
    writer = ShardWriter(directory, prefix, max_count=per_shard)
    for n in range(n_shards * per_shard):
        theta = rng.uniform(0, _math.radians(75), 16)
        phi = rng.uniform(0, 2 * _math.pi, 16)
        dist = rng.uniform(0.2, 1.5, 16)
        p3 = _np.stack([_np.sin(theta) * _np.cos(phi), _np.sin(theta) * _np.sin(phi), _np.cos(theta)],
                       -1) * dist[:, None]
        p3 = p3.astype(_np.float32)
        uv = cam.project(p3[HEATMAP_TO_POSE].astype(_np.float64))
        kp = _np.concatenate([uv, _np.full((15, 1), 2.0)], -1).astype(_np.float32)
        img = None
        if image:
            img = _np.zeros((size, size, 3), _np.uint8)
            img[circle] = rng.integers(60, 200, 3).astype(_np.uint8)
        key = f"{prefix}{n // per_shard:02d}x{n % per_shard:04d}"
        keys.append(key)
        writer.write(Sample(key=key, kp2d=kp, meta=make_meta(source, "train", cam, frame=n, action="Talking",
                                                              action_category=3),
                            image=img, pose3d=p3 if pose3d else None))
    names = writer.close()
    return [str(_pathlib_path(directory) / name) for name in sorted(names)], keys


def _pathlib_path(p):
    from pathlib import Path

    return Path(p)


@_pytest.fixture
def make_fisheye_shards(tmp_path):
    """Factory: make_fisheye_shards(name="train", **kw) -> (shard paths, keys) under tmp_path/name."""

    def make(name: str = "train", **kw):
        return write_fisheye_shards(tmp_path / name, **kw)

    return make


def read_all(out) -> dict:
    """Every sample of the shards under `out` (a recipe's output folder), decoded, by key (each key once)."""
    from egopose_pl.data.sample import decode
    from egopose_pl.data.shards import expand_paths, iter_raw_samples

    samples = {}
    for shard in expand_paths([str(out)]):
        for raw in iter_raw_samples(shard):
            s = decode(raw, shard)
            assert s.key not in samples
            samples[s.key] = s
    return samples
