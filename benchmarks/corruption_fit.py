"""Stage-1 heatmaps vs the pose-only corruption on the same frames, to fit CorruptionConfig (not a test).

Runs a HeatmapStage checkpoint on shards with images and renders the corrupted maps of the same frames from
their labels (a pose-only datamodule over the same shards: same order, keys checked). For each labelled
joint inside the heatmap grid it measures on both maps (`map_stats`): peak height, width (from the area
above half the peak; sigma for a Gaussian, heatmap px), 2D error of the decoded argmax vs the label
(heatmap px) and the largest value beyond 3 sigma of the argmax relative to the peak (a second mode), and
compares them per joint group (upper: Neck and arms; lower: legs; visibility 2 = visible, 1 = occluded):
median and interquartile range of peak, width and error, and the fractions of maps with a low peak
(< 0.1), a gross error (> 0.1 x heatmap size, the PCK@0.1 radius) and a second mode (> 0.5 of the peak),
and width_depth_r: the correlation of width with the joint's distance from the camera (frames with 3D),
per joint, averaged over the group's joints (the depth a lifter could read off the map width). Prints a
markdown table, then one JSON line.

    python benchmarks/corruption_fit.py --checkpoint runs/demo/heatmap/checkpoints/best.ckpt \\
        --shards 'runs/demo/data/synthetic/test-*.tar'
    ... --corruption '{"occluded_peak_range": [0.2, 0.6]}'   # try other CorruptionConfig values
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from egopose_pl.data import heatmaps as hm
from egopose_pl.data.batch import normalise_images
from egopose_pl.data.corruption import CorruptionConfig
from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
from egopose_pl.inference.model import load_heatmap_net
from egopose_pl.skeleton import HEATMAP_JOINTS, HEATMAP_TO_POSE, UPPER_BODY

UPPER = np.array([n in UPPER_BODY for n in HEATMAP_JOINTS])  # (K,) Neck and arms
GROUPS = {"upper visible": (True, 2), "upper occluded": (True, 1), "lower visible": (False, 2),
          "lower occluded": (False, 1)}
MEASURES = ("peak", "width", "error")
SCALARS = ("low_peak_frac", "gross_frac", "two_mode_frac", "width_depth_r")


def map_stats(maps: np.ndarray, centres: np.ndarray, sigma: float) -> dict[str, np.ndarray]:
    """maps (N, K, h, w), label centres (N, K, 2) heatmap px, base sigma -> (N, K) each: "peak", "width"
    (sqrt(cells above half the peak / (2 pi ln 2)), heatmap px: sigma for a Gaussian), "error" (heatmap px)
    and "second" (the map's maximum beyond 3 sigma of the argmax cell / the peak)."""
    coords, peak = hm.decode(maps)
    h, w = maps.shape[-2:]
    cell = maps.reshape(*maps.shape[:2], -1).argmax(-1)
    yy, xx = np.mgrid[:h, :w]
    far = np.hypot(yy - (cell // w)[..., None, None], xx - (cell % w)[..., None, None]) > 3 * sigma
    safe = np.where(peak > 0, peak, np.nan)
    half = (maps > 0.5 * peak[..., None, None]).sum((-2, -1))
    return {"peak": peak, "width": np.where(peak > 0, np.sqrt(half / (2 * np.pi * np.log(2))), np.nan),
            "error": np.linalg.norm(coords - centres, axis=-1),
            "second": np.where(far, maps, -np.inf).max((-2, -1)) / safe}


def summarise(values: np.ndarray) -> dict[str, float | None]:
    """Median and quartiles of the finite values (None when there are none)."""
    v = values[np.isfinite(values)]
    q25, median, q75 = np.percentile(v, [25, 50, 75]) if len(v) else (None, None, None)
    return {k: None if x is None else round(float(x), 3) for k, x in (("median", median), ("q25", q25), ("q75", q75))}


def depth_correlation(width: np.ndarray, distance: np.ndarray, sel: np.ndarray) -> float | None:
    """width, distance (N, K), sel (N, K) bool -> mean over joints of Pearson r(width, distance) on the
    selected finite entries (joints with fewer than 10 or a constant value skipped; None if none is left)."""
    rs = []
    for j in range(width.shape[1]):
        ok = sel[:, j] & np.isfinite(width[:, j]) & np.isfinite(distance[:, j])
        if ok.sum() >= 10 and width[ok, j].std() > 0 and distance[ok, j].std() > 0:
            rs.append(np.corrcoef(width[ok, j], distance[ok, j])[0, 1])
    return round(float(np.mean(rs)), 3) if rs else None


def run_sigma(checkpoint: Path) -> float:
    """data.sigma of the run's config.yaml beside checkpoints/, else the codec's default."""
    config = checkpoint.resolve().parents[1] / "config.yaml"
    if config.is_file():
        return float((yaml.safe_load(config.read_text()).get("data") or {}).get("sigma", hm.DEFAULT_SIGMA))
    return hm.DEFAULT_SIGMA


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=Path, help="HeatmapStage checkpoint")
    parser.add_argument("--shards", required=True, nargs="+", help="shards with images (files, globs)")
    parser.add_argument("--sigma", type=float, help="heatmap sigma (default: the run's config.yaml, else 1.5)")
    parser.add_argument("--corruption", default="{}", help="JSON of CorruptionConfig fields to override")
    parser.add_argument("--max-samples", type=int, default=0, help="stop after this many frames (0: all)")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args(argv)
    saved = load_heatmap_net(args.checkpoint)
    net = saved.net.to(args.device)
    codec = hm.HeatmapCodec(saved.image_size)
    sigma = args.sigma or run_sigma(args.checkpoint)
    corruption = CorruptionConfig(**{k: tuple(v) if isinstance(v, list) else v
                                     for k, v in json.loads(args.corruption).items()})
    loaders = [EgoPoseDataModule(test_sources=[SourceConfig("fit", args.shards, augmentation="none")],
                                 image_size=saved.image_size, sigma=sigma,
                                 batch_size=args.batch_size, num_workers=0, pose_only=pose_only,
                                 corruption=corruption).test_dataloader() for pose_only in (False, True)]
    per: dict[str, list[dict]] = {"stage1": [], "corrupted": []}
    labelled, visibility, distance, samples = [], [], [], 0
    with torch.no_grad():
        for images, poses in zip(*loaders):
            if images["key"] != poses["key"]:
                raise RuntimeError(f"image and pose-only loaders disagree: {images['key']} vs {poses['key']}")
            predicted = net(normalise_images(images["image"].to(args.device))).float().cpu().numpy()
            centres = codec.to_heatmap(images["kp2d"][..., :2].numpy())
            per["stage1"].append(map_stats(predicted, centres, sigma))
            per["corrupted"].append(map_stats(poses["input_heatmaps"].numpy(), centres, sigma))
            labelled.append((images["joint_weight"].numpy() > 0) & codec.in_view(images["kp2d"].numpy()))
            absolute = (images["pose3d"] + images["root3d"][:, None]).numpy()[:, HEATMAP_TO_POSE]
            distance.append(np.where(images["has_3d"].numpy()[:, None], np.linalg.norm(absolute, axis=-1), np.nan))
            visibility.append(images["kp2d"][..., 2].numpy())
            samples += len(images["key"])
            if args.max_samples and samples >= args.max_samples:
                break
    labelled, visibility, distance = np.concatenate(labelled), np.concatenate(visibility), np.concatenate(distance)
    upper = np.broadcast_to(UPPER, labelled.shape)
    gross = 0.1 * codec.heatmap_size
    groups = {}
    for group, (is_upper, vis) in GROUPS.items():
        sel = labelled & (upper == is_upper) & (visibility == vis)
        groups[group] = {"joints": int(sel.sum())}
        for name, batches in per.items():
            values = {m: np.concatenate([b[m] for b in batches])[sel] for m in batches[0]}
            groups[group][name] = {m: summarise(values[m]) for m in MEASURES}
            hits = {"low_peak_frac": values["peak"] < 0.1, "gross_frac": values["error"] > gross,
                    "two_mode_frac": values["second"] > 0.5}
            groups[group][name].update({k: round(float(v.mean()), 3) if sel.any() else None for k, v in hits.items()})
            groups[group][name]["width_depth_r"] = depth_correlation(
                np.concatenate([b["width"] for b in batches]), distance, sel)
    result = {"checkpoint": str(args.checkpoint), "samples": samples, "image_size": codec.image_size,
              "heatmap_size": codec.heatmap_size, "sigma": sigma, "corruption": dataclasses.asdict(corruption),
              "groups": groups}
    print(markdown(groups))
    print(json.dumps(result))
    return result


def markdown(groups: dict) -> str:
    """Table: one row per group and measure, stage 1 vs corrupted as median [q25, q75], then the scalars."""

    def cell(s):
        return f"{s['median']:.2f} [{s['q25']:.2f}, {s['q75']:.2f}]"

    def scalar(v):
        return "n/a" if v is None else f"{v:.3f}"

    lines = ["| group (joints) | measure | stage 1 | corrupted |", "|---|---|---|---|"]
    for group, g in groups.items():
        if not g["joints"]:
            continue
        for m in MEASURES:
            lines.append(f"| {group} ({g['joints']}) | {m} | {cell(g['stage1'][m])} | {cell(g['corrupted'][m])} |")
        for k in SCALARS:
            lines.append(f"| {group} ({g['joints']}) | {k} | {scalar(g['stage1'][k])} | {scalar(g['corrupted'][k])} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
