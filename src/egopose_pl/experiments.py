"""The main jobs, each a sequence of real `egopose` CLI runs on generated synthetic data.

- `egopose demo --out runs/demo`: synthetic data -> lifting stage (dual, pose-only) -> CPU heatmap stage
  -> end-to-end fine-tuning -> test -> report (tables + figures).
- `egopose experiment table2 --out runs/table2`: the paper's Table 2 ablation (coordinate / single /
  dual lifter, same data and budget, heatmaps with detector-like uncertainty).
- `egopose experiment mixing --out runs/mixing`: 50% of the subjects with 3D, then the same plus the other
  50% as 2D-only samples (lambda_p = 0).
Every training step goes through `python -m egopose_pl fit/test` in a subprocess, exactly as a user runs it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

from .recipes.synthetic import generate
from .report import PAPER_TABLE2, format_table2, normalize_results

CONF = Path(__file__).resolve().parents[2] / "conf"


def _conf(name: str) -> str:
    path = CONF / name
    if not path.exists():
        raise FileNotFoundError(f"config {path} not found (run from a checkout of egopose_pl)")
    return str(path)


def egopose(*args: str) -> None:
    """Run one `egopose` command in a subprocess; raise with the command line when it fails."""
    cmd = [sys.executable, "-m", "egopose_pl", *map(str, args)]
    print("\n$ egopose " + " ".join(map(str, args)), flush=True)
    if subprocess.run(cmd).returncode != 0:
        raise RuntimeError(f"command failed: {' '.join(cmd)}")


def fit_and_test(job: str, data: str, root: Path, shards_root: Path, *overrides: str) -> dict:
    """`egopose fit` then `egopose test` on the best checkpoint; returns the run's results.json."""
    common = ["--config", _conf(job), "--config", _conf(data), "--shards_root", str(shards_root),
              "--trainer.default_root_dir", str(root), *overrides]
    egopose("fit", *common)
    egopose("test", *common, "--ckpt_path", str(root / "checkpoints" / "best.ckpt"))
    return json.loads((root / "results.json").read_text())


def _no_progress_bar(quiet: bool) -> list[str]:
    return ["--trainer.enable_progress_bar", "false"] if quiet else []


def demo(out: Path, subjects: int = 10, frames: int = 100, pose_subjects: int = 20, pose_frames: int = 1000,
         lifting_epochs: int = 4, heatmap_epochs: int = 8, e2e_epochs: int = 1, workers: int = 2,
         quiet: bool = False, extra: Sequence[str] = ()) -> dict[str, Path]:
    """The whole pipeline on synthetic data; returns the paths of the report and the checkpoints. `extra`:
    CLI arguments appended to every `egopose fit` / `test` (e.g. ["--trainer.accelerator", "gpu"])."""
    start = time.time()
    shards = out / "data"
    print(f"[demo] generating synthetic data under {shards}", flush=True)
    generate(shards / "synthetic", subjects, frames, seed=0, workers=workers)
    generate(shards / "synthetic_pose", pose_subjects, pose_frames, seed=1, pose_only=True, workers=workers)
    extra = [*_no_progress_bar(quiet), *extra]
    lifting = fit_and_test("lifting_cpu.yaml", "data/synthetic_pose.yaml", out / "lifting", shards,
                           "--trainer.max_epochs", str(lifting_epochs), *extra)
    heatmap = fit_and_test("heatmap_cpu.yaml", "data/synthetic.yaml", out / "heatmap", shards,
                           "--trainer.max_epochs", str(heatmap_epochs), *extra)
    e2e = fit_and_test("end_to_end_cpu.yaml", "data/synthetic.yaml", out / "end_to_end", shards,
                       "--trainer.max_epochs", str(e2e_epochs),
                       "--model.init_args.heatmap_checkpoint", str(out / "heatmap" / "checkpoints" / "best.ckpt"),
                       "--model.init_args.lifter_checkpoint", str(out / "lifting" / "checkpoints" / "best.ckpt"),
                       *extra)
    shutil.copy(out / "end_to_end" / "results.json", out / "results.json")
    figures = sorted((out / "end_to_end" / "figures").rglob("*.png"))
    lines = [
        "# egopose demo report (synthetic data, CPU-sized models)", "",
        f"Made by `egopose demo --out {out}` in {(time.time() - start) / 60:.1f} min.", "",
        "## 3D pose error (mm, Neck-relative, test subjects)", "",
        format_table2({"lifting stage alone (corrupted heatmaps from 2D labels)": lifting,
                       "end to end (image -> 3D)": e2e}), "",
        f"Heatmap stage PCK@0.1: {normalize_results(heatmap).get('pck', float('nan')):.3f}; "
        f"end to end PCK@0.1: {normalize_results(e2e).get('pck', float('nan')):.3f}.", "",
        "## Figures", "",
        *[f"![{p.stem}]({p.relative_to(out)})" for p in figures], "",
        "Per-joint tables: `end_to_end/results.md`, `lifting/results.md`, `heatmap/results.md`.",
    ]
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return {"report": report, "results": out / "results.json",
            "lifting checkpoint": out / "lifting" / "checkpoints" / "best.ckpt",
            "heatmap checkpoint": out / "heatmap" / "checkpoints" / "best.ckpt",
            "end-to-end checkpoint": out / "end_to_end" / "checkpoints" / "best.ckpt"}


def table2(out: Path, subjects: int = 24, frames: int = 1000, epochs: int = 6, batches: int = 200,
           workers: int = 2, quiet: bool = True) -> Path:
    """Coordinate (Martinez-style), single- and dual-branch lifters, same data and budget."""
    shards = out / "data"
    generate(shards / "synthetic_pose", subjects, frames, seed=2, pose_only=True, workers=workers)
    rows = {}
    for name, lifter in (("Martinez-style (2D coords)", "coordinate"), ("single-branch", "single"),
                         ("dual-branch", "dual")):
        rows[name] = fit_and_test("lifting.yaml", "data/synthetic_pose.yaml", out / lifter, shards,
                                  "--model.init_args.lifter.kind", lifter, "--trainer.max_epochs", str(epochs),
                                  "--data.batches_per_epoch", str(batches), "--data.batch_size", "32",
                                  "--data.num_workers", "1", "--trainer.accelerator", "cpu",
                                  "--trainer.precision", "32", *_no_progress_bar(quiet))
    table = out / "table2.md"
    table.write_text("# Table 2 on synthetic data (mm)\n\n"
                     f"`egopose experiment table2 --out {out}`: {subjects} subjects x {frames} frames, "
                     f"{epochs} x {batches} steps of batch 32 per model, 368 px / 47x47 heatmaps.\n\n"
                     + format_table2(rows) + "\n\nThe paper (xR-EgoPose test set):\n\n"
                     + format_table2(PAPER_TABLE2) + "\n")
    return table


def mixing(out: Path, subjects: int = 24, frames: int = 1000, epochs: int = 6, batches: int = 200,
           workers: int = 2, quiet: bool = True) -> Path:
    """Dual-branch lifter on 3D subjects alone vs the same plus as many 2D-only subjects."""
    shards = out / "data"
    generate(shards / "with_3d", subjects // 2, frames, seed=3, pose_only=True, workers=workers)
    generate(shards / "only_2d", subjects // 2, frames, seed=4, pose_only=True, workers=workers)
    common = ["--trainer.max_epochs", str(epochs), "--data.batches_per_epoch", str(batches),
              "--data.batch_size", "32", "--data.num_workers", "1", "--trainer.accelerator", "cpu",
              "--trainer.precision", "32", *_no_progress_bar(quiet)]
    three_d = {"name": "with_3d", "shards": [str(shards / "with_3d" / "train-*.tar")], "use_3d": True}
    two_d = {"name": "only_2d", "shards": [str(shards / "only_2d" / "train-*.tar")], "use_3d": False}
    evaluation = ["--data.val_sources", json.dumps([{"name": "with_3d", "augmentation": "none",
                                                     "shards": [str(shards / "with_3d" / "val-*.tar")]}]),
                  "--data.test_sources", json.dumps([{"name": "with_3d", "augmentation": "none",
                                                      "shards": [str(shards / "with_3d" / "test-*.tar")]}])]
    rows = {}
    for name, sources in (("50% 3D", [three_d]),
                          ("50% 3D + 50% 2D-only", [dict(three_d, weight=0.5), dict(two_d, weight=0.5)])):
        tag = "mixed" if len(sources) > 1 else "3d_only"
        rows[name] = fit_and_test("lifting.yaml", "data/synthetic_pose.yaml", out / tag, shards,
                                  "--data.train_sources", json.dumps(sources), *evaluation, *common)
    table = out / "mixing.md"
    table.write_text("# Mixing 2D-only samples (dual-branch lifter, synthetic data, mm)\n\n"
                     f"`egopose experiment mixing --out {out}`\n\n" + format_table2(rows) + "\n")
    return table


def demo_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="egopose demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/demo")
    parser.add_argument("--subjects", type=int, default=10, help="subjects rendered with images")
    parser.add_argument("--frames", type=int, default=100, help="frames per rendered subject")
    parser.add_argument("--pose-subjects", type=int, default=20, help="pose-only subjects for the lifter")
    parser.add_argument("--pose-frames", type=int, default=1000)
    parser.add_argument("--lifting-epochs", type=int, default=4)
    parser.add_argument("--heatmap-epochs", type=int, default=8)
    parser.add_argument("--e2e-epochs", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.epilog = "Arguments after -- (e.g. -- --trainer.accelerator gpu) are passed to every egopose fit / test."
    cut = argv.index("--") if "--" in argv else len(argv)
    a, extra = parser.parse_args(argv[:cut]), argv[cut + 1:]
    paths = demo(Path(a.out), a.subjects, a.frames, a.pose_subjects, a.pose_frames, a.lifting_epochs,
                 a.heatmap_epochs, a.e2e_epochs, a.workers, a.quiet, extra)
    results = normalize_results(json.loads(paths["results"].read_text()))
    print(f"\n[demo] end-to-end test MPJPE {results['mpjpe_mm']:.1f} mm "
          f"(upper {results['upper_mm']:.1f}, lower {results['lower_mm']:.1f})")
    for name, path in paths.items():
        print(f"[demo] {name}: {path}")
    return 0


def experiment_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="egopose experiment", description="the paper's experiments on synthetic data")
    parser.add_argument("name", choices=["table2", "mixing"])
    parser.add_argument("--out", default=None)
    parser.add_argument("--subjects", type=int, default=24)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--batches", type=int, default=200, help="training batches per epoch")
    a = parser.parse_args(argv)
    run = {"table2": table2, "mixing": mixing}[a.name]
    table = run(Path(a.out or f"runs/{a.name}"), a.subjects, a.frames, a.epochs, a.batches)
    print(table.read_text())
    print(f"[experiment] table: {table}")
    return 0
