"""Heatmap-stage training throughput (images/s) per precision, and what the data loader costs (not a test).

Measured in one process, for each precision asked (`32`, `bf16-mixed`, `16-mixed`):
  model_images_per_s  HeatmapStage training steps on ONE batch kept on the device: normalisation
                      (on_after_batch_transfer), forward, masked heatmap MSE, backward, Adam step. The
                      compute alone; the batch comes from the real datamodule (fisheye + photometric
                      augmentation) over synthetic shards this script renders first.
  fit_images_per_s    with --fit: Lightning's Trainer.fit on the same stage and the datamodule's training
                      loader (`--workers` DataLoader workers, pinned memory on CUDA): framework + data path.
  peak_memory_gb      CUDA only: torch.cuda.max_memory_allocated during the model-only steps.
Ratios: each precision's model_images_per_s over 32-bit's (when both ran), and fit over model-only
(1.0 means the loader keeps the device fed). Timing starts after --warmup steps (cudnn autotuning,
allocator, worker start-up) and is closed with a device synchronise.

    python benchmarks/training.py                          # CPU size: ResNet-18, 256 px, batch 8
    python benchmarks/training.py --paper --fit            # ResNet-101, 368 px, batch 32; on CUDA 32 + bf16-mixed
    python benchmarks/training.py --paper --fit --workers 12 --precision bf16-mixed
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

import lightning as L
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig  # noqa: E402
from egopose_pl.models import HeatmapNetConfig  # noqa: E402
from egopose_pl.recipes.synthetic import generate  # noqa: E402
from egopose_pl.stages import HeatmapStage  # noqa: E402

AUTOCAST = {"32": None, "bf16-mixed": torch.bfloat16, "16-mixed": torch.float16}


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def model_rate(stage: HeatmapStage, batch: dict, device: torch.device, precision: str, warmup: int,
               steps: int) -> tuple[float, float | None]:
    """Images/s of training steps on one on-device batch; peak CUDA memory (GB) or None."""
    opt = stage.configure_optimizers()
    dtype = AUTOCAST[precision]
    scaler = torch.amp.GradScaler(device.type, enabled=dtype is torch.float16)
    stage.train()

    def step() -> None:
        b = stage.on_after_batch_transfer(batch, 0)
        with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
            loss, _ = stage.loss(b, stage(b))
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    for _ in range(warmup):
        step()
    synchronize(device)
    t = time.perf_counter()
    for _ in range(steps):
        step()
    synchronize(device)
    rate = steps * len(batch["key"]) / (time.perf_counter() - t)
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    return rate, peak


class StepTimer(L.Callback):
    """Wall time from the start of batch `warmup` to the end of training (device synchronised)."""

    def __init__(self, warmup: int):
        self.warmup, self.start, self.seconds = warmup, None, None

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step == self.warmup and self.start is None:
            synchronize(pl_module.device)
            self.start = time.perf_counter()

    def on_train_end(self, trainer, pl_module) -> None:
        synchronize(pl_module.device)
        self.seconds = time.perf_counter() - self.start


def fit_rate(make_stage, datamodule: EgoPoseDataModule, device: torch.device, precision: str, warmup: int,
             steps: int) -> float:
    """Images/s of Trainer.fit on the datamodule's training loader."""
    timer = StepTimer(warmup)
    trainer = L.Trainer(accelerator=device.type, devices=1, precision=precision, max_steps=warmup + steps,
                        limit_val_batches=0, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, callbacks=[timer])
    trainer.fit(make_stage(), train_dataloaders=datamodule.train_dataloader())
    return steps * datamodule.batch_size / timer.seconds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paper", action="store_true", help="ResNet-101, 368 px, batch 32 (overrides the three below)")
    ap.add_argument("--depth", type=int, default=18, choices=(18, 34, 50, 101), help="ResNet depth")
    ap.add_argument("--size", type=int, default=256, help="input image side, px")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--precision", nargs="+", choices=sorted(AUTOCAST),
                    help="default: 32 and bf16-mixed on CUDA, 32 on CPU")
    ap.add_argument("--steps", type=int, default=20, help="timed steps per measurement")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--fit", action="store_true", help="also time Trainer.fit with the data loader")
    ap.add_argument("--workers", type=int, default=4, help="DataLoader workers for --fit")
    ap.add_argument("--frames", type=int, default=64, help="synthetic frames rendered for the shards")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args(argv)
    if args.paper:
        args.depth, args.size, args.batch = 101, 368, 32
    device = torch.device(args.device)
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)  # no banner per Trainer
    warnings.filterwarnings("ignore", module=r"lightning\.")  # no val loop, IterableDataset __len__, ...
    precisions = args.precision or (["32", "bf16-mixed"] if device.type == "cuda" else ["32"])
    torch.backends.cudnn.benchmark = True

    work = Path(tempfile.mkdtemp(prefix="egopose_train_bench_"))
    try:
        t = time.perf_counter()
        generate(work / "synthetic", subjects=1, frames_per_subject=args.frames, image_size=args.size)
        print(f"rendered {args.frames} frames at {args.size} px in {time.perf_counter() - t:.1f} s")
        datamodule = EgoPoseDataModule(
            train_sources=[SourceConfig("synthetic", [str(work / "synthetic/train-*.tar")])], batch_size=args.batch,
            num_workers=args.workers, image_size=args.size, batches_per_epoch=10**9,
            shuffle_buffer=min(args.frames, 100), pin_memory=device.type == "cuda")

        def make_stage() -> HeatmapStage:
            torch.manual_seed(0)
            return HeatmapStage(image_size=args.size, heatmap_net=HeatmapNetConfig(args.depth))

        first = next(iter(datamodule.train_dataset()))  # one batch of the training stream, in this process
        batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in first.items()}
        results: dict[str, dict] = {}
        for precision in precisions:
            rate, peak = model_rate(make_stage().to(device), batch, device, precision, args.warmup, args.steps)
            results[precision] = {"model_images_per_s": round(rate, 2)}
            if peak is not None:
                results[precision]["peak_memory_gb"] = round(peak, 2)
            line = f"{precision:>10}: model-only {rate:.1f} images/s"
            if args.fit:
                fit = fit_rate(make_stage, datamodule, device, precision, args.warmup, args.steps)
                results[precision].update(fit_images_per_s=round(fit, 2), fit_over_model=round(fit / rate, 3))
                line += f", Trainer.fit with {args.workers} workers {fit:.1f} images/s ({fit / rate:.2f} of model-only)"
            print(line + ("" if peak is None else f", peak {peak:.2f} GB"))
        if "32" in results:
            for _precision, r in results.items():
                r["speedup_vs_32"] = round(r["model_images_per_s"] / results["32"]["model_images_per_s"], 3)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps({"device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
                      "backbone_depth": args.depth, "image_size": args.size, "batch_size": args.batch,
                      "steps": args.steps, "warmup": args.warmup, "workers": args.workers if args.fit else None,
                      "threads": torch.get_num_threads(), "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
