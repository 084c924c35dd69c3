"""What a training checkpoint costs: its size and the seconds one save takes (not a test).

A HeatmapStage of the paper's size (ResNet-101, conf/heatmap.yaml) is trained one step through Trainer.fit (so the
checkpoint holds the Adam moments, as `last.ckpt` does), then saved `--saves` times with `trainer.save_checkpoint`
(what PeriodicCheckpoint calls) into `--dir` (default: a temporary folder on this machine's disk; point it at the
cluster's run file system to measure that). The input is tiny (`--size`, default 64 px): the checkpoint's size and
save time do not depend on it. From the median save and a step rate (`--steps-per-s`, given: not measured here),
the share of a run each checkpoint cadence costs: save_s / (every / steps_per_s + save_s). `--devices 2` runs it
under CPU DDP (gloo): every rank calls the save, rank 0 writes, the others wait at its barrier, as in a DDP run.

    python benchmarks/checkpoint.py                                  # ResNet-101, this disk
    python benchmarks/checkpoint.py --devices 2                      # the same under 2-rank CPU DDP
    python benchmarks/checkpoint.py --dir /nfs/runs/tmp --steps-per-s 25 --every 500 5000
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import lightning as L
from lightning.pytorch.strategies import DDPStrategy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig  # noqa: E402
from egopose_pl.models import HeatmapNetConfig  # noqa: E402
from egopose_pl.recipes.synthetic import generate  # noqa: E402
from egopose_pl.stages import HeatmapStage  # noqa: E402


def cadence_share(save_s: float, every: int, steps_per_s: float) -> float:
    """The share of wall time spent saving when a save of `save_s` seconds follows every `every` steps."""
    return save_s / (every / steps_per_s + save_s)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--depth", type=int, default=101, choices=(18, 34, 50, 101), help="ResNet depth")
    ap.add_argument("--size", type=int, default=64, help="input side of the one training step, px")
    ap.add_argument("--saves", type=int, default=5, help="timed saves")
    ap.add_argument("--dir", type=Path, default=None, help="where the checkpoints are written (default: a temp dir)")
    ap.add_argument("--steps-per-s", type=float, default=25.0,
                    help="training steps/s the cadence shares assume (default 25: an H100 estimate, not measured)")
    ap.add_argument("--every", type=int, nargs="+", default=[500, 5000], help="checkpoint cadences, steps")
    ap.add_argument("--devices", type=int, default=1, help="CPU processes; > 1: DDP over gloo")
    args = ap.parse_args(argv)
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", module=r"lightning\.")
    work = Path(tempfile.mkdtemp(prefix="egopose_ckpt_bench_"))
    target = args.dir or work / "checkpoints"
    target.mkdir(parents=True, exist_ok=True)
    try:
        generate(work / "synthetic", subjects=1, frames_per_subject=4, image_size=args.size)
        data = EgoPoseDataModule(train_sources=[SourceConfig("synthetic", [str(work / "synthetic/train-*.tar")])],
                                 batch_size=2, num_workers=0, image_size=args.size, batches_per_epoch=1,
                                 shuffle_buffer=4)
        strategy = DDPStrategy(process_group_backend="gloo") if args.devices > 1 else "auto"
        trainer = L.Trainer(accelerator="cpu", devices=args.devices, strategy=strategy, max_steps=1,
                            limit_val_batches=0, logger=False,
                            enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
        trainer.fit(HeatmapStage(image_size=args.size, heatmap_net=HeatmapNetConfig(args.depth)),
                    train_dataloaders=data.train_dataloader())
        seconds, path = [], target / "bench_last.ckpt"
        for _ in range(args.saves):
            start = time.perf_counter()
            trainer.save_checkpoint(path)
            seconds.append(time.perf_counter() - start)
        trainer.strategy.barrier()
        if not trainer.is_global_zero:
            return 0
        size_mb = path.stat().st_size / 2**20
        path.unlink()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    median = statistics.median(seconds)
    shares = {str(every): round(cadence_share(median, every, args.steps_per_s), 5) for every in args.every}
    save_s = {"min": round(min(seconds), 3), "median": round(median, 3), "max": round(max(seconds), 3)}
    out = {"depth": args.depth, "devices": args.devices, "size_mb": round(size_mb, 1), "save_s": save_s,
           "saves": args.saves,
           "dir": str(args.dir or "temp"), "steps_per_s_assumed": args.steps_per_s, "share_of_run": shares}
    print(f"ResNet-{args.depth} checkpoint: {size_mb:.0f} MB, save {median:.2f} s (median of {args.saves}); at "
          f"{args.steps_per_s:g} steps/s: " + ", ".join(f"every {k} steps {v:.2%}" for k, v in shares.items()))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
