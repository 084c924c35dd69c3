"""Heatmap-stage training throughput (images/s), MFU, and what the data loader costs (not a test).

Measured in one process, for each precision asked (`32`, `bf16-mixed`, `16-mixed`):
  model_images_per_s  HeatmapStage training steps on ONE batch kept on the device: normalisation
                      (on_after_batch_transfer), forward, masked heatmap MSE, backward, Adam step. The
                      compute alone; the batch comes from the real datamodule (fisheye + photometric
                      augmentation) over synthetic shards this script renders first.
  fit_images_per_s    with --fit: Lightning's Trainer.fit on the same stage and the datamodule's training
                      loader (`--workers` DataLoader workers, pinned memory on CUDA): framework + data path.
                      Timing starts after --warmup steps plus workers x 2 (the loader's prefetch: batches made
                      during start-up would otherwise serve the timed steps).
  mfu                 FLOPs of one training step (torch.utils.flop_counter.FlopCounterMode: forward + backward)
                      x steps/s / the peak: --peak-tflops, else the dense bf16 tensor peak of a known GPU
                      (PEAK_TFLOPS; every precision is measured against it); none on a CPU without --peak-tflops.
  peak_memory_gb      CUDA only: torch.cuda.max_memory_allocated during the model-only steps.
Ratios: each precision's model_images_per_s over 32-bit's (when both ran), and fit over model-only
(1.0 means the loader keeps the device fed). --steps (default 200) are timed after --warmup steps (cudnn
autotuning, allocator, worker start-up), closed with a device synchronise.

--config conf/X.yaml runs exactly that job config through `egopose fit` (its batch, precision, loader, workers,
logging, checkpoint callbacks, progress bar) on synthetic shards rendered at its image size, for --warmup +
--steps steps (validation off: it is not in the timed steps); arguments after `--` go to `egopose fit`.

    python benchmarks/training.py                          # CPU size: ResNet-18, 256 px, batch 8
    python benchmarks/training.py --paper --fit            # conf/heatmap.yaml's size: ResNet-101, 368 px, batch 16
    python benchmarks/training.py --paper --fit --workers 12 --precision bf16-mixed --peak-tflops 989
    python benchmarks/training.py --config conf/heatmap.yaml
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
from egopose_pl.training.callbacks import StepTimer

AUTOCAST = {"32": None, "bf16-mixed": torch.bfloat16, "16-mixed": torch.float16}
# dense bf16 / fp16 tensor-core peaks, TFLOP/s (vendor data sheets); first matching name wins
PEAK_TFLOPS = {"H100 PCIe": 756.0, "H100": 989.0, "H200": 989.0, "GH200": 989.0, "B200": 2250.0, "A100": 312.0,
               "L40S": 362.0, "L4": 121.0, "A10": 125.0, "V100": 125.0}
PREFETCH_FACTOR = 2  # torch DataLoader's default: batches each worker makes ahead


def peak_tflops(device: torch.device, given: float | None) -> float | None:
    """--peak-tflops, else the table's entry for the CUDA device's name, else None."""
    if given is not None or device.type != "cuda":
        return given
    name = torch.cuda.get_device_name(device)
    return next((v for k, v in PEAK_TFLOPS.items() if k in name), None)


def step_flops(stage, batch: dict) -> int:
    """FLOPs of one training step's forward + backward (FlopCounterMode counts by shapes, whatever the dtype)."""
    from torch.utils.flop_counter import FlopCounterMode

    stage.train()
    counter = FlopCounterMode(display=False)
    with counter:
        b = stage.on_after_batch_transfer(batch, 0)
        loss, _ = stage.loss(b, stage(b))
        loss.backward()
    stage.zero_grad(set_to_none=True)
    return counter.get_total_flops()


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


def fit_rate(make_stage, datamodule: EgoPoseDataModule, device: torch.device, precision: str, warmup: int,
             steps: int) -> float:
    """Images/s of Trainer.fit on the datamodule's training loader."""
    timer = StepTimer(warmup)
    trainer = L.Trainer(accelerator=device.type, devices=1, precision=precision, max_steps=warmup + steps,
                        limit_val_batches=0, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, callbacks=[timer])
    trainer.fit(make_stage(), train_dataloaders=datamodule.train_dataloader())
    return timer.steps * datamodule.batch_size / timer.seconds


def config_run(args, extra: list[str], work: Path) -> dict:
    """`egopose fit` of exactly args.config on synthetic shards: images/s over the timed steps, FLOPs, MFU."""
    import yaml

    from egopose_pl.cli.lightning import run_lightning_cli

    config = yaml.safe_load(Path(args.config).read_text())
    data, model = config.get("data", {}), config.get("model", {}).get("class_path", "")
    stage_files = [] if model.endswith("HeatmapStage") else \
        ["--model.init_args.heatmap_checkpoint", "null", "--model.init_args.lifter_checkpoint", "null"]
    warmup = args.warmup + cli_workers(extra, data) * PREFETCH_FACTOR
    pose_only, size = bool(data.get("pose_only")), int(data.get("image_size", 368))
    name = "synthetic_pose" if pose_only else "synthetic"
    generate(work / name, subjects=1, frames_per_subject=args.frames, image_size=size, pose_only=pose_only)
    conf = Path(__file__).resolve().parents[1] / "conf"
    cli = run_lightning_cli(
        ["fit", "--config", args.config, "--config", str(conf / f"data/{name}.yaml"), "--shards_root", str(work),
         "--trainer.default_root_dir", str(work / "run"), "--trainer.max_steps", str(warmup + args.steps),
         "--trainer.limit_val_batches", "0", "--trainer.num_sanity_val_steps", "0", *stage_files,
         "--trainer.callbacks+=egopose_pl.callbacks.StepTimer", "--trainer.callbacks.warmup", str(warmup), *extra])
    timer = next(c for c in cli.trainer.callbacks if isinstance(c, StepTimer))
    dm, stage = cli.datamodule, cli.model
    rate = timer.steps * dm.batch_size / timer.seconds
    batch = next(iter(dm.train_dataset()))
    batch = {k: v.to(stage.device) if torch.is_tensor(v) else v for k, v in batch.items()}
    flops = step_flops(stage, batch)
    peak = peak_tflops(stage.device, args.peak_tflops)
    return {"config": args.config, "extra": extra, "precision": str(cli.trainer.precision),
            "batch_size": dm.batch_size, "workers": dm.num_workers, "timed_steps": timer.steps,
            "fit_images_per_s": round(rate, 2), "gflops_per_image": round(flops / dm.batch_size / 1e9, 2),
            "mfu": None if peak is None else float(f"{flops / dm.batch_size * rate / (peak * 1e12):.4g}")}


def cli_workers(extra: list[str], data: dict) -> int:
    """The DataLoader workers the run will have: a `--data.num_workers N` in `extra`, else the config's."""
    if "--data.num_workers" in extra:
        return int(extra[extra.index("--data.num_workers") + 1])
    return int(data.get("num_workers", 4))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paper", action="store_true",
                    help="conf/heatmap.yaml's size: ResNet-101, 368 px, batch 16 (overrides the three below)")
    ap.add_argument("--depth", type=int, default=18, choices=(18, 34, 50, 101), help="ResNet depth")
    ap.add_argument("--size", type=int, default=256, help="input image side, px")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--precision", nargs="+", choices=sorted(AUTOCAST),
                    help="default: 32 and bf16-mixed on CUDA, 32 on CPU")
    ap.add_argument("--steps", type=int, default=200, help="timed steps per measurement")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--fit", action="store_true", help="also time Trainer.fit with the data loader")
    ap.add_argument("--workers", type=int, default=4, help="DataLoader workers for --fit")
    ap.add_argument("--frames", type=int, default=64, help="synthetic frames rendered for the shards")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--peak-tflops", type=float, help="the device's peak for MFU (default: PEAK_TFLOPS by name)")
    ap.add_argument("--config", help="run exactly this job config through `egopose fit` (arguments after -- too)")
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    args = ap.parse_args(argv[:argv.index("--")] if "--" in argv else argv)
    if args.config:
        logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
        warnings.filterwarnings("ignore", module=r"lightning\.")
        work = Path(tempfile.mkdtemp(prefix="egopose_train_bench_"))
        try:
            out = config_run(args, extra, work)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        print(f"{args.config}: {out['fit_images_per_s']} images/s over {out['timed_steps']} steps, "
              f"{out['gflops_per_image']} GFLOP per image, MFU {out['mfu']}")
        print(json.dumps(out))
        return 0
    if args.paper:
        args.depth, args.size, args.batch = 101, 368, 16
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
        flops_per_image = step_flops(make_stage().to(device), batch) / args.batch
        peak_flops = peak_tflops(device, args.peak_tflops)
        results: dict[str, dict] = {}
        for precision in precisions:
            rate, peak = model_rate(make_stage().to(device), batch, device, precision, args.warmup, args.steps)
            mfu = None if peak_flops is None else flops_per_image * rate / (peak_flops * 1e12)
            results[precision] = {"model_images_per_s": round(rate, 2),
                                  "mfu": None if mfu is None else float(f"{mfu:.4g}")}
            if peak is not None:
                results[precision]["peak_memory_gb"] = round(peak, 2)
            line = f"{precision:>10}: model-only {rate:.1f} images/s" + ("" if mfu is None else f" (MFU {mfu:.1%})")
            if args.fit:
                fit_warmup = args.warmup + args.workers * PREFETCH_FACTOR
                fit = fit_rate(make_stage, datamodule, device, precision, fit_warmup, args.steps)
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
                      "threads": torch.get_num_threads(), "gflops_per_image": round(flops_per_image / 1e9, 2),
                      "peak_tflops": peak_flops, "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
