"""The main jobs, each a sequence of real `egopose` CLI runs on generated synthetic data.

- `egopose demo --out runs/demo`: the paper's chain on synthetic data: lifting stage (dual, pose-only) ->
  CPU heatmap stage -> its heatmaps over the rendered frames -> lifter fine-tuned on them -> end to end ->
  tests -> report (tables + figures).
- `egopose experiment table2 --out runs/table2`: the paper's Table 2 ablation (coordinate / single /
  dual lifter, same data and budget, heatmaps with detector-like uncertainty).
- `egopose experiment mixing --out runs/mixing`: 50% of the subjects with 3D, then the same plus the other
  50% as 2D-only samples (lambda_p = 0).
- `egopose experiment motion --out runs/motion`: the dual-branch lifter trained pose-only on procedural motion,
  the Bandai-Namco clips, both, and the wide procedural families (equal budgets, >= 3 seeds), each tested on
  held-apart procedural subjects, held-apart Bandai-Namco clips and the CMU clips (../shared/data/mocap).
Every training step goes through `python -m egopose_pl fit/test/evaluate` in a subprocess, exactly as a user
runs it.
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

import numpy as np

from .errors import InputError
from .recipes.synthetic import generate
from .report import PAPER_TABLE2, format_table2, markdown_table, normalize_results

CONF = Path(__file__).resolve().parents[2] / "conf"
MOCAP = Path(__file__).resolve().parents[3] / "shared" / "data" / "mocap"  # ../shared beside the checkout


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
    egopose("fit", *_job_args(job, data, root, shards_root, *overrides))
    return test_only(job, data, root, shards_root, root / "checkpoints" / "best.ckpt", *overrides)


def test_only(job: str, data: str, root: Path, shards_root: Path, checkpoint: Path, *overrides: str) -> dict:
    """`egopose test` of `checkpoint` on the test sources of `data`, writing into `root`; its results.json."""
    egopose("test", *_job_args(job, data, root, shards_root, *overrides), "--ckpt_path", str(checkpoint))
    return json.loads((root / "results.json").read_text())


def _job_args(job: str, data: str, root: Path, shards_root: Path, *overrides: str) -> list[str]:
    return ["--config", _conf(job), "--config", _conf(data), "--shards_root", str(shards_root),
            "--trainer.default_root_dir", str(root), *overrides]


def _no_progress_bar(quiet: bool) -> list[str]:
    return ["--trainer.enable_progress_bar", "false"] if quiet else []


def demo(out: Path, subjects: int = 10, frames: int = 100, pose_subjects: int = 20, pose_frames: int = 1000,
         lifting_epochs: int = 4, heatmap_epochs: int = 8, finetune_epochs: int = 2, e2e_epochs: int = 1,
         workers: int = 2, quiet: bool = False, extra: Sequence[str] = ()) -> dict[str, Path]:
    """The paper's chain on synthetic data: the lifter pre-trained pose-only -> the heatmap stage -> its
    heatmaps written over the rendered frames (`egopose heatmaps`) -> the lifter fine-tuned on them -> end to
    end. Four 3D figures on the same rendered test frames (the lifter on label heatmaps, on stage-1 heatmaps
    before and after fine-tuning, end to end) and PCK before / after end-to-end training. Returns the paths
    of the report and the checkpoints. `extra`: CLI arguments appended to every `egopose fit` / `test`."""
    start = time.time()
    shards = out / "data"
    print(f"[demo] generating synthetic data under {shards}", flush=True)
    generate(shards / "synthetic", subjects, frames, seed=0, workers=workers)
    generate(shards / "synthetic_pose", pose_subjects, pose_frames, seed=1, pose_only=True, workers=workers)
    extra = [*_no_progress_bar(quiet), *extra]
    lifting_ckpt = out / "lifting" / "checkpoints" / "best.ckpt"
    heatmap_ckpt = out / "heatmap" / "checkpoints" / "best.ckpt"
    finetuned_ckpt = out / "lifting_finetuned" / "checkpoints" / "best.ckpt"
    fit_and_test("lifting_cpu.yaml", "data/synthetic_pose.yaml", out / "lifting", shards,
                 "--trainer.max_epochs", str(lifting_epochs), *extra)
    heatmap = fit_and_test("heatmap_cpu.yaml", "data/synthetic.yaml", out / "heatmap", shards,
                           "--trainer.max_epochs", str(heatmap_epochs), *extra)
    egopose("heatmaps", str(heatmap_ckpt), str(shards / "synthetic"), "--out", str(shards / "synthetic_stage1"))
    on_labels = test_only("lifting_cpu.yaml", "data/synthetic.yaml", out / "lifting_on_labels", shards,
                          lifting_ckpt, *extra)
    on_stage1 = test_only("lifting_cpu.yaml", "data/synthetic_stage1.yaml", out / "lifting_on_stage1", shards,
                          lifting_ckpt, *extra)
    finetuned = fit_and_test("lifting_cpu.yaml", "data/synthetic_stage1.yaml", out / "lifting_finetuned", shards,
                             "--model.init_args.lifter_checkpoint", str(lifting_ckpt),
                             "--trainer.max_epochs", str(finetune_epochs), *extra)
    e2e = fit_and_test("end_to_end_cpu.yaml", "data/synthetic.yaml", out / "end_to_end", shards,
                       "--trainer.max_epochs", str(e2e_epochs),
                       "--model.init_args.heatmap_checkpoint", str(heatmap_ckpt),
                       "--model.init_args.lifter_checkpoint", str(finetuned_ckpt), *extra)
    shutil.copy(out / "end_to_end" / "results.json", out / "results.json")
    rows = {"lifter (pose-only) on label heatmaps": on_labels,
            "lifter (pose-only) on stage-1 heatmaps": on_stage1,
            "lifter fine-tuned on stage-1 heatmaps": finetuned,
            "end to end (image -> 3D)": e2e}
    summary = {name: normalize_results(r) for name, r in rows.items()}
    pck = {"heatmap stage": normalize_results(heatmap).get("pck"), "end to end": summary[list(rows)[-1]].get("pck")}
    (out / "chain.json").write_text(json.dumps({"mpjpe_mm": {k: v["mpjpe_mm"] for k, v in summary.items()},
                                                "pck": pck}, indent=1) + "\n")
    figures = sorted((out / "end_to_end" / "figures").rglob("*.png"))
    n_test = summary[list(rows)[-1]]["samples"]
    lines = [
        "# egopose demo report (synthetic data, CPU-sized models)", "",
        f"Made by `egopose demo --out {out}` in {(time.time() - start) / 60:.1f} min.", "",
        f"## The chain, image -> heatmaps -> lifter -> 3D (mm, Neck-relative, the same {n_test} rendered test "
        "frames)", "",
        format_table2(rows), "",
        f"PCK@0.1 of the heatmaps: heatmap stage {pck['heatmap stage']:.3f}, after end-to-end training "
        f"{pck['end to end']:.3f}.", "",
        "## Figures", "",
        *[f"![{p.stem}]({p.relative_to(out)})" for p in figures], "",
        "Per-joint tables: `<run>/results.md` in each run folder.",
    ]
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return {"report": report, "results": out / "results.json", "chain": out / "chain.json",
            "lifting checkpoint": lifting_ckpt, "heatmap checkpoint": heatmap_ckpt,
            "fine-tuned lifting checkpoint": finetuned_ckpt,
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


# -- motion: what real motion buys a lifter --------------------------------------------------------------
MOTION_ARMS = {  # arm -> training datasets (equal weights)
    "procedural": ("procedural",), "bandai": ("bandai",), "procedural + bandai": ("procedural", "bandai"),
    "wide procedural": ("wide",),
}
MOTION_TESTS = {  # test set -> (dataset, shard pattern)
    "procedural subjects": ("procedural", "test-*.tar"), "Bandai-Namco clips": ("bandai", "test-*.tar"),
    "CMU clips": ("cmu", "*.tar"),
}
QUICK_MOTION = {"subjects": 3, "frames": 12, "epochs": 1, "batches": 2, "batch_size": 4, "image_size": 64}


def _motion_data(shards: Path, mocap: Path, subjects: int, frames: int, workers: int) -> dict[str, dict]:
    """Generate the four pose-only datasets (resumable); their summaries."""
    for corpus in ("bandai1", "cmu"):
        if not (mocap / corpus).is_dir():
            raise InputError(f"{mocap / corpus}: motion corpus not found (see README: egopose experiment motion)")
    made = {
        "procedural": generate(shards / "procedural", subjects, frames, seed=11, pose_only=True, workers=workers),
        "wide": generate(shards / "wide", subjects, frames, seed=11, pose_only=True, workers=workers,
                         families=["wide"]),
        "bandai": generate(shards / "bandai", subjects, frames, seed=12, pose_only=True, workers=workers,
                           motion=[str(mocap / "bandai1")], units="cm"),
        "cmu": generate(shards / "cmu", max(1, subjects // 4), frames, seed=13, pose_only=True, workers=workers,
                        motion=[str(mocap / "cmu")], units="cmu"),
    }
    return {name: summary.to_dict() for name, summary in made.items()}


def _mean_std(values: Sequence[float]) -> str:
    return f"{np.mean(values):.1f} ± {np.std(values, ddof=1) if len(values) > 1 else 0.0:.1f}"


def _motion_figure(path: Path, table: dict[str, dict[str, list[float]]]) -> None:
    """Grouped bars: MPJPE (mm) per test set, one bar per arm, mean with the seeds' std as error bars."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 3.6), dpi=110)
    ax = fig.add_subplot()
    width = 0.8 / len(table)
    for k, (arm, per_set) in enumerate(table.items()):
        x = np.arange(len(per_set)) + (k - (len(table) - 1) / 2) * width
        values = list(per_set.values())
        ax.bar(x, [np.mean(v) for v in values], width, yerr=[np.std(v, ddof=1) if len(v) > 1 else 0 for v in values],
               label=arm, capsize=3)
    ax.set_xticks(np.arange(len(MOTION_TESTS)), list(MOTION_TESTS))
    ax.set_ylabel("MPJPE (mm)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)


def motion(out: Path, subjects: int = 40, frames: int = 160, epochs: int = 2, batches: int = 100, seeds: int = 3,
           batch_size: int = 32, image_size: int = 256, workers: int = 2, mocap: Path = MOCAP,
           quiet: bool = True, command: str | None = None) -> Path:
    """The lifter (lifting_cpu.yaml, pose-only) trained on each MOTION_ARMS arm with `seeds` seeds and the same
    budget (epochs x batches x batch_size), each tested on every MOTION_TESTS set (`egopose evaluate --set`).
    Resumable: a run whose three results exist is kept. Writes motion.md (headed by `command`), results.json
    and motion.png into `out`; returns the report's path."""
    start = time.time()
    shards = out / "data"
    data = _motion_data(shards, Path(mocap), subjects, frames, workers)
    common = ["--trainer.max_epochs", str(epochs), "--data.batches_per_epoch", str(batches),
              "--data.batch_size", str(batch_size), "--data.image_size", str(image_size), "--data.num_workers", "1",
              *_no_progress_bar(quiet)]
    runs = [(arm, seed) for seed in range(seeds) for arm in MOTION_ARMS]
    table: dict[str, dict[str, list[float]]] = {arm: {t: [] for t in MOTION_TESTS} for arm in MOTION_ARMS}
    for done, (arm, seed) in enumerate(runs, 1):
        root = out / "runs" / arm.replace(" + ", "_and_").replace(" ", "_") / f"seed{seed}"
        results = {t: root / "eval" / t.replace(" ", "_") / "results.json" for t in MOTION_TESTS}
        if not all(p.exists() for p in results.values()):
            checkpoint = root / "checkpoints" / "best.ckpt"
            if not checkpoint.exists():
                shutil.rmtree(root, ignore_errors=True)  # an interrupted fit starts again
                sources = [{"name": d, "shards": [str(shards / d / "train-*.tar")], "augmentation": "fisheye",
                            "use_3d": True, "weight": 1.0 / len(MOTION_ARMS[arm])} for d in MOTION_ARMS[arm]]
                val = [{"name": d, "shards": [str(shards / d / "val-*.tar")], "augmentation": "none"}
                       for d in MOTION_ARMS[arm]]
                egopose("fit", *_job_args("lifting_cpu.yaml", "data/synthetic_pose.yaml", root, shards),
                        "--seed_everything", str(seed), "--data.train_sources", json.dumps(sources),
                        "--data.val_sources", json.dumps(val), *common)
            egopose("evaluate", str(checkpoint), "--out", str(root / "eval"), "--accelerator", "cpu",
                    "--batch-size", str(batch_size),
                    *(a for t, (d, pattern) in MOTION_TESTS.items()
                      for a in ("--set", f"{t.replace(' ', '_')}={shards / d / pattern}")))
        for t, path in results.items():
            table[arm][t].append(normalize_results(json.loads(path.read_text()))["mpjpe_mm"])
        elapsed = (time.time() - start) / 60
        print(f"[motion] {done}/{len(runs)} {arm}, seed {seed}: "
              + ", ".join(f"{t} {table[arm][t][-1]:.1f} mm" for t in MOTION_TESTS)
              + f"; {elapsed:.1f} min, ~{elapsed / done * (len(runs) - done):.1f} min left", flush=True)
    base = table["procedural"]
    paired = {arm: {t: [a - b for a, b in zip(per_set[t], base[t])] for t in MOTION_TESTS}
              for arm, per_set in table.items() if arm != "procedural"}
    config = {"subjects": subjects, "frames": frames, "epochs": epochs, "batches": batches, "seeds": seeds,
              "batch_size": batch_size, "image_size": image_size, "mocap": str(mocap)}
    clips = {name: {split: len(names) for split, names in summary["motion"]["clips"].items()}
             for name, summary in data.items() if "motion" in summary}
    (out / "results.json").write_text(json.dumps({"config": config, "mpjpe_mm": table, "paired_vs_procedural": paired,
                                                  "clips": clips}, indent=1) + "\n")
    _motion_figure(out / "motion.png", table)
    sets = list(MOTION_TESTS)
    report = out / "motion.md"
    report.write_text("\n".join([
        "# What real motion buys a lifter (dual-branch, pose-only, MPJPE mm)", "",
        f"`{command or f'egopose experiment motion --out {out}'}`: {subjects} subjects x {frames} frames per "
        f"dataset, {epochs} x {batches} steps of batch {batch_size} "
        f"per model at {image_size} px, seeds 0-{seeds - 1}; {(time.time() - start) / 60:.1f} min.", "",
        f"Clips per split (train / val / test): Bandai-Namco {'/'.join(str(n) for n in clips['bandai'].values())}; "
        f"CMU: all {clips['cmu']['test']} clips, test only (never trained on).", "",
        "## Mean ± std over seeds", "",
        markdown_table(["trained on", *sets], [[arm, *(_mean_std(per_set[t]) for t in sets)]
                                               for arm, per_set in table.items()]), "",
        "## Paired differences to the procedural arm (same seed; negative = better)", "",
        markdown_table(["trained on", *sets], [[arm, *(_mean_std(per_set[t]) for t in sets)]
                                               for arm, per_set in paired.items()]), "",
        "![MPJPE per test set](motion.png)", "",
    ]))
    return report


def demo_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="egopose demo", description=(
        "The paper's chain on generated synthetic data: lifting stage (pose-only) -> heatmap stage -> its heatmaps "
        "-> lifter fine-tuned on them -> end to end -> tests -> <out>/report.md."),
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter, epilog=(
                                         "Arguments after -- (e.g. -- --trainer.accelerator gpu) are passed to "
                                         "every egopose fit / test."))
    parser.add_argument("--out", default="runs/demo", help="output folder: data, one run folder per stage, report.md")
    parser.add_argument("--subjects", type=int, default=10, help="subjects rendered with images")
    parser.add_argument("--frames", type=int, default=100, help="frames per rendered subject")
    parser.add_argument("--pose-subjects", type=int, default=20, help="pose-only subjects for the lifter")
    parser.add_argument("--pose-frames", type=int, default=1000, help="frames per pose-only subject")
    parser.add_argument("--lifting-epochs", type=int, default=4, help="lifter epochs on pose-only heatmaps")
    parser.add_argument("--heatmap-epochs", type=int, default=8, help="heatmap-stage epochs")
    parser.add_argument("--finetune-epochs", type=int, default=2, help="lifter epochs on stage-1 heatmaps")
    parser.add_argument("--e2e-epochs", type=int, default=1, help="end-to-end epochs")
    parser.add_argument("--workers", type=int, default=2, help="processes generating the synthetic data")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def demo_main(argv: list[str]) -> int:
    parser = demo_parser()
    cut = argv.index("--") if "--" in argv else len(argv)
    a, extra = parser.parse_args(argv[:cut]), argv[cut + 1:]
    paths = demo(Path(a.out), a.subjects, a.frames, a.pose_subjects, a.pose_frames, a.lifting_epochs,
                 a.heatmap_epochs, a.finetune_epochs, a.e2e_epochs, a.workers, a.quiet, extra)
    chain = json.loads(paths["chain"].read_text())
    print("\n[demo] test MPJPE (mm) on the rendered test frames:")
    for name, value in chain["mpjpe_mm"].items():
        print(f"[demo]   {name}: {value:.1f}")
    print(f"[demo] PCK@0.1: heatmap stage {chain['pck']['heatmap stage']:.3f}, "
          f"after end to end {chain['pck']['end to end']:.3f}")
    for name, path in paths.items():
        print(f"[demo] {name}: {path}")
    return 0


def experiment_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="egopose experiment", description="the paper's experiments on synthetic data",
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("name", choices=["table2", "mixing", "motion"],
                        help="table2: coordinate / single / dual lifter; mixing: 3D alone vs 3D + 2D-only samples; "
                             "motion: procedural vs real (Bandai-Namco) motion vs both vs the wide families")
    parser.add_argument("--out", default=None, help="output folder, runs/<name> when None")
    parser.add_argument("--subjects", type=int, default=None,
                        help="pose-only subjects generated per dataset (None: table2 / mixing 24, motion 40)")
    parser.add_argument("--frames", type=int, default=None, help="frames per subject (None: 1000, motion 160)")
    parser.add_argument("--epochs", type=int, default=None, help="training epochs per model (None: 6, motion 2)")
    parser.add_argument("--batches", type=int, default=None,
                        help="training batches per epoch (None: 200, motion 100)")
    parser.add_argument("--seeds", type=int, default=3, help="motion: training seeds per arm (>= 3 for the report)")
    parser.add_argument("--mocap", default=str(MOCAP), help="motion: folder holding bandai1/ and cmu/")
    parser.add_argument("--quick", action="store_true",
                        help=f"motion: a tiny run for tests ({', '.join(f'{k} {v}' for k, v in QUICK_MOTION.items())})")
    return parser


def experiment_main(argv: list[str]) -> int:
    parser = experiment_parser()
    a = parser.parse_args(argv)
    sizes = {k: v for k, v in (("subjects", a.subjects), ("frames", a.frames), ("epochs", a.epochs),
                               ("batches", a.batches)) if v is not None}
    out = Path(a.out or f"runs/{a.name}")
    if a.name == "motion":
        try:
            table = motion(out, **{**(QUICK_MOTION if a.quick else {}), **sizes}, seeds=a.seeds,
                           mocap=Path(a.mocap), command=" ".join(["egopose", "experiment", *argv]))
        except InputError as e:  # a missing corpus or a bad motion file, named
            print(f"egopose experiment motion: {e}", file=sys.stderr)
            return 2
    else:
        if a.quick or a.seeds != 3 or a.mocap != str(MOCAP):
            parser.error("--quick, --seeds and --mocap belong to the motion experiment")
        table = {"table2": table2, "mixing": mixing}[a.name](out, **sizes)
    print(table.read_text())
    print(f"[experiment] table: {table}")
    return 0
