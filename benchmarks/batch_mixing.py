"""How iid are the training batches? Distinct subjects (or sequences) per batch against the iid expectation
(not a test).

A shard holds one subject (the synthetic recipe) or 500 consecutive frames of one sequence (the real
datasets' recipes, recipes/common.py); a training stream that reads one shard at a time fills its batches from
one or two of them. Measured here with the loaders' own code (EgoPoseDataModule, pose-only so no image is
decoded; the shard layout is what matters), over the first `--batches` batches, for each `--open-shards`:
  demo_rendered  the demo's rendered set (10 subjects x 100 frames, 6 train subjects), heatmap_cpu's loader
                 (batch 8, shuffle buffer 200, 1 worker): distinct subjects per batch
  demo_pose      the demo's pose-only set (20 x 1000, 14 train subjects), lifting_cpu's loader (batch 32,
                 buffer 500, 1 worker): distinct subjects per batch
  long_sequences an xR-EgoPose-like layout: 16 subjects each one 3000-frame sequence, the train split
                 re-sharded into 500-frame shards of consecutive frames (as recipes/common.py writes), the
                 paper's heatmap loader (batch 16, buffer 1000, 1 worker): distinct sequences per batch
  iid            the expectation for batches drawn without replacement from the split's frames
  ratio          mean distinct / iid (the target: >= 0.8)
Last line: one JSON object.

    python benchmarks/batch_mixing.py [--batches 30] [--open-shards 1 4 16] [--frames-scale 1.0]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
from egopose_pl.data.recipe_runner import ShardWriter
from egopose_pl.data.sample import decode
from egopose_pl.data.shards import expand_paths, iter_raw_samples
from egopose_pl.recipes.synthetic import generate

LAYOUTS = {  # name -> (subjects, frames, generate kwargs, batch size, shuffle buffer, group, reshard to)
    "demo_rendered": (10, 100, {}, 8, 200, "subject", None),
    "demo_pose": (20, 1000, {}, 32, 500, "subject", None),
    "long_sequences": (16, 3000, {"families": ["walking"], "sequence_frames": 3000}, 16, 1000, "sequence", 500),
}


def group_of(key: str, group: str) -> str:
    """A synthetic key synth_SSSS_QQQ_TTTTT -> its subject (synth_SSSS) or sequence (synth_SSSS_QQQ)."""
    return "_".join(key.split("_")[:2 if group == "subject" else 3])


def iid_distinct(sizes: list[int], batch: int) -> float:
    """Expected distinct groups in `batch` frames drawn without replacement from groups of `sizes` frames."""
    total = sum(sizes)
    expected = 0.0
    for n in sizes:
        miss = np.prod([(total - n - i) / (total - i) for i in range(batch)]) if total - n >= batch else 0.0
        expected += 1.0 - miss
    return float(expected)


def reshard(src: Path, dst: Path, per_shard: int) -> Path:
    """The train shards of `src` rewritten in order into shards of `per_shard` consecutive samples."""
    with ShardWriter(dst, "train", max_count=per_shard) as writer:
        for url in expand_paths([str(src / "train-*.tar")]):
            for raw in iter_raw_samples(url):
                writer.write(decode(raw, url, decode_images=False))
    return dst


def measure(train: Path, group: str, batch: int, buffer: int, open_shards: int, batches: int) -> list[int]:
    data = EgoPoseDataModule(train_sources=[SourceConfig("train", [str(train / "train-*.tar")])],
                             batch_size=batch, num_workers=1, image_size=256, pose_only=True,
                             batches_per_epoch=batches, shuffle_buffer=buffer, open_shards=open_shards)
    return [len({group_of(k, group) for k in b["key"]}) for b in data.train_dataloader()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, default=30)
    parser.add_argument("--open-shards", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--frames-scale", type=float, default=1.0, help="frames per subject x this (tests: small)")
    args = parser.parse_args(argv)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (subjects, frames, kwargs, batch, buffer, group, per_shard) in LAYOUTS.items():
            root = Path(tmp) / name
            frames = max(1, round(frames * args.frames_scale))
            kwargs = {k: min(v, frames) if k == "sequence_frames" else v for k, v in kwargs.items()}
            generate(root / "raw", subjects, frames, seed=1, pose_only=True, workers=2, **kwargs)
            train = reshard(root / "raw", root / "resharded", per_shard) if per_shard else root / "raw"
            sizes = Counter(group_of(decode(raw, url, decode_images=False).key, group)
                            for url in expand_paths([str(train / "train-*.tar")]) for raw in iter_raw_samples(url))
            iid = iid_distinct(list(sizes.values()), batch)
            row = {"groups": len(sizes), "shards": len(expand_paths([str(train / "train-*.tar")])),
                   "batch": batch, "buffer": buffer, "iid": round(iid, 2)}
            for k in args.open_shards:
                distinct = measure(train, group, batch, buffer, k, args.batches)
                row[f"open_shards_{k}"] = {"distinct": round(float(np.mean(distinct)), 2),
                                           "ratio": round(float(np.mean(distinct)) / iid, 3)}
                print(f"{name}: open_shards {k}: {np.mean(distinct):.2f} distinct {group}s per batch of {batch} "
                      f"(iid {iid:.2f}, ratio {np.mean(distinct) / iid:.2f})", flush=True)
            results[name] = row
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
