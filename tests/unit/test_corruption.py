"""Detector-like corruption of pose-only heatmaps: no depth leak by default, occlusion, split peaks, zero maps,
determinism; benchmarks/corruption_fit.py end to end on a tiny random HeatmapStage."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from egopose_pl.camera import xr_egopose_camera
from egopose_pl.data import heatmaps as hm
from egopose_pl.data.corruption import CorruptionConfig, corrupt_heatmaps
from egopose_pl.skeleton import HEATMAP_JOINTS, HEATMAP_TO_POSE, NUM_HEATMAP_JOINTS, NUM_JOINTS

S, H, SIGMA = 368, 47, 1.5
CODEC = hm.HeatmapCodec(S, SIGMA)
CLEAN = {"jitter_prob": 0.0, "miss_prob": 0.0, "swap_prob": 0.0, "split_prob": 0.0, "occluded_split_prob": 0.0}


def load_fit():
    spec = importlib.util.spec_from_file_location(
        "corruption_fit_benchmark", Path(__file__).resolve().parents[2] / "benchmarks" / "corruption_fit.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


FIT = load_fit()


def widths(maps: np.ndarray, kp: np.ndarray) -> dict[str, np.ndarray]:
    """(K, h, w) maps of (K, 3) image-px labels -> the benchmark's peak / width / error, (K,) each."""
    centres = hm.image_to_heatmap(kp[None, :, :2], S, H)
    return {k: v[0] for k, v in FIT.map_stats(maps[None], centres, SIGMA).items()}


def joint(name: str) -> int:
    return HEATMAP_JOINTS.index(name)


def at(xy_heatmap, v: float = 2.0) -> np.ndarray:
    """Image-px [x, y, v] of a heatmap-px position."""
    return np.array([*hm.heatmap_to_image(np.asarray(xy_heatmap, np.float64), S, H), v], np.float32)


def random_pose(rng: np.random.Generator, depth: tuple[float, float]) -> np.ndarray:
    """(J, 3) camera-frame joints at distances U(depth) metres within 60 degrees of the optical axis."""
    theta, phi = rng.uniform(0, np.radians(60), NUM_JOINTS), rng.uniform(0, 2 * np.pi, NUM_JOINTS)
    ray = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    return ray * rng.uniform(*depth, NUM_JOINTS)[:, None]


@pytest.mark.parametrize("density_prob", [0.0, 1.0])
def test_width_does_not_follow_depth_unless_the_density_option_is_on(density_prob):
    cam = xr_egopose_camera(800, S)
    rng = np.random.default_rng(0)
    cfg = CorruptionConfig(density_prob=density_prob, **CLEAN)
    depth, width = [], []
    for _ in range(60):
        pose = random_pose(rng, (0.3, 0.9))
        kp = np.concatenate([cam.project(pose[HEATMAP_TO_POSE]), np.full((NUM_HEATMAP_JOINTS, 1), 2.0)], -1)
        kp = kp.astype(np.float32)
        inner = ((kp[:, :2] > 40) & (kp[:, :2] < S - 40)).all(-1)  # whole Gaussians on the grid
        w = widths(corrupt_heatmaps(kp, cam, pose, CODEC, cfg, rng), kp)["width"]
        depth.append(np.linalg.norm(pose[HEATMAP_TO_POSE], axis=-1)[inner])
        width.append(w[inner])
    depth, width = np.concatenate(depth), np.concatenate(width)
    assert len(depth) > 400
    r = np.corrcoef(depth, width)[0, 1]
    if density_prob == 0:
        assert abs(r) < 0.1
        assert 0.8 < np.median(width) / (SIGMA * cfg.width_median) < 1.2
    else:
        assert r > 0.6


def test_occluded_joints_get_lower_and_wider_peaks():
    cam = xr_egopose_camera(800, S)
    cfg = CorruptionConfig(**CLEAN)
    rng = np.random.default_rng(1)
    grid = np.stack(np.meshgrid(np.linspace(10, 36, 5), np.linspace(10, 36, 3)), -1).reshape(-1, 2)
    stats = {1: [], 2: []}
    for n in range(80):
        vis = 1.0 + (np.arange(NUM_HEATMAP_JOINTS) + n) % 2  # alternate occluded / visible
        kp = np.stack([at(xy, v) for xy, v in zip(grid, vis)])
        s = widths(corrupt_heatmaps(kp, cam, None, CODEC, cfg, rng), kp)
        for v in (1, 2):
            stats[v].append(np.stack([s["peak"], s["width"]], -1)[vis == v])
    occluded, visible = (np.concatenate(stats[v]).mean(0) for v in (1, 2))
    assert occluded[0] < visible[0] - 0.05  # peak
    assert occluded[1] > visible[1] * 1.02  # width
    lo, hi = cfg.occluded_peak_range
    assert lo - 0.05 < np.concatenate(stats[1])[:, 0].min() and np.concatenate(stats[1])[:, 0].max() <= hi + 1e-6


def local_maxima(m: np.ndarray, floor: float) -> list[tuple[int, int]]:
    """(x, y) cells above `floor` and above their 8 neighbours."""
    padded = np.pad(m, 1)
    neighbours = np.stack([padded[1 + dy:1 + dy + m.shape[0], 1 + dx:1 + dx + m.shape[1]]
                           for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx])
    ys, xs = np.nonzero((m > floor) & (m > neighbours.max(0)))
    return list(zip(xs.tolist(), ys.tolist()))


@pytest.mark.parametrize("second", ["partner", "limb"])
def test_a_split_peak_has_a_second_mode_at_the_partner_or_along_the_limb(second):
    elbow, partner, parent = joint("LeftForeArm"), joint("RightForeArm"), joint("LeftArm")
    kp = np.zeros((NUM_HEATMAP_JOINTS, 3), np.float32)
    kp[elbow], kp[partner], kp[parent] = at((10, 30), 1.0), at((36, 30)), at((10, 6))
    kp[parent if second == "partner" else partner, 2] = 0.0  # leave one option only
    cfg = CorruptionConfig(**{**CLEAN, "occluded_split_prob": 1.0, "split_peak_range": (0.5, 0.9)})
    for seed in range(10):
        m = corrupt_heatmaps(kp, None, None, CODEC, cfg, np.random.default_rng(seed))[elbow]
        modes = local_maxima(m, 0.1 * m.max())
        assert len(modes) == 2 and (10, 30) in modes
        x, y = next(p for p in modes if p != (10, 30))
        if second == "partner":
            assert (x, y) == (36, 30)
        else:
            lo, hi = cfg.split_limb_range
            assert x == 10 and lo - 0.1 <= (30 - y) / 24 <= hi + 0.1
        assert m[y, x] <= m[30, 10] * cfg.split_peak_range[1] + 1e-6


def test_joints_off_the_grid_or_unlabelled_give_zero_maps():
    kp = np.stack([at((x, 20)) for x in np.linspace(8, 38, NUM_HEATMAP_JOINTS)])
    off = [joint("LeftHand"), joint("RightFoot"), joint("LeftForeArm")]
    kp[off[0], :2] = (-100, 150)
    kp[off[1]] = (150, S + 100, 1)  # occluded, split towards an on-grid partner / parent: still zero
    kp[off[2], 2] = 0
    cfg = CorruptionConfig(split_prob=1.0, occluded_split_prob=1.0, miss_prob=0.0, swap_prob=0.0)
    for seed in range(5):
        maps = corrupt_heatmaps(kp, None, None, CODEC, cfg, np.random.default_rng(seed))
        assert (maps[off] == 0).all()
        assert (maps[np.setdiff1d(np.arange(NUM_HEATMAP_JOINTS), off)].max((-2, -1)) > 0.1).all()


def test_deterministic_for_a_seed_and_misses_and_swaps():
    rng = np.random.default_rng(3)
    kp = np.concatenate([rng.uniform(40, S - 40, (NUM_HEATMAP_JOINTS, 2)), rng.integers(1, 3, (15, 1))], -1)
    cfg = CorruptionConfig(split_prob=0.5, swap_prob=0.5)
    a, b, c = (corrupt_heatmaps(kp, None, None, CODEC, cfg, np.random.default_rng(s)) for s in (7, 7, 8))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert (corrupt_heatmaps(kp, None, None, CODEC, dataclasses.replace(cfg, miss_prob=1.0),
                             np.random.default_rng(0)) == 0).all()
    fixed = dataclasses.replace(cfg, split_prob=0.0, swap_prob=0.0, miss_prob=0.0)
    plain = corrupt_heatmaps(kp, None, None, CODEC, fixed, np.random.default_rng(0))
    swapped = corrupt_heatmaps(kp, None, None, CODEC, dataclasses.replace(fixed, swap_prob=1.0),
                               np.random.default_rng(0))
    moved = [j for j in range(NUM_HEATMAP_JOINTS) if not np.allclose(swapped[j], plain[j])]
    assert len(moved) == 2 and HEATMAP_JOINTS[moved[0]].replace("Left", "Right") == HEATMAP_JOINTS[moved[1]]


def test_corruption_fit_benchmark_on_a_tiny_random_stage(tmp_path, capsys):
    import lightning.pytorch as pl
    import torch

    from egopose_pl.models import HeatmapNetConfig
    from egopose_pl.recipes.synthetic import generate
    from egopose_pl.stages import HeatmapStage

    from helpers.stage_batches import loader, make_batch

    generate(tmp_path / "data", subjects=2, frames_per_subject=5, image_size=64)
    torch.manual_seed(0)
    trainer = pl.Trainer(max_steps=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, accelerator="cpu", default_root_dir=tmp_path)
    trainer.fit(HeatmapStage(image_size=64, heatmap_net=HeatmapNetConfig(18, 32)), loader([make_batch(2, 64)]))
    trainer.save_checkpoint(tmp_path / "hm.ckpt", weights_only=True)
    FIT.main(["--checkpoint", str(tmp_path / "hm.ckpt"), "--shards", str(tmp_path / "data" / "*.tar"),
              "--batch-size", "4", "--device", "cpu", "--corruption",
              '{"peak_range": [0.5, 0.9], "split_prob": 0}'])
    printed = capsys.readouterr().out.strip().splitlines()
    out = json.loads(printed[-1])
    assert printed[0].startswith("| group (joints) | measure | stage 1 | corrupted |")
    assert out["samples"] == 10 and (out["image_size"], out["heatmap_size"]) == (64, 7)
    assert out["sigma"] == hm.DEFAULT_SIGMA and out["corruption"]["peak_range"] == [0.5, 0.9]
    assert set(out["groups"]) == set(FIT.GROUPS)
    visible = out["groups"]["upper visible"]
    assert visible["joints"] > 0
    for name in ("stage1", "corrupted"):
        assert set(visible[name]) == {*FIT.MEASURES, *FIT.SCALARS}
        for measure in FIT.MEASURES:
            s = visible[name][measure]
            assert s["q25"] <= s["median"] <= s["q75"]
    assert 0.5 * 0.7 < visible["corrupted"]["peak"]["median"] <= 0.9 + 1e-6  # peak_range, less off-centre cells
