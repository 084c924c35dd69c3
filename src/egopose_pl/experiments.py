"""The main jobs, each a sequence of real `egopose` CLI runs on generated synthetic data.

- `egopose demo --out runs/demo`: the paper's chain on synthetic data: lifting stage (dual, pose-only) ->
  CPU heatmap stage -> its heatmaps over the rendered frames -> lifter fine-tuned on them -> end to end ->
  tests -> report (tables + figures).
- `egopose experiment table2 --out runs/table2`: the paper's Table 2 on stage-1 heatmaps (coordinate /
  single / dual lifter, a lambda_hm sweep, depth-leak controls), over seeds.
- `egopose experiment mixing --out runs/mixing`: 2D-only samples through the images: the 3D half of the
  training subjects alone, with the 2D-only half (equal 3D exposure), and a steps control, over seeds.
- `egopose experiment motion --out runs/motion`: the dual-branch lifter trained pose-only on procedural motion,
  the Bandai-Namco clips, both, and the wide procedural families (equal budgets, >= 3 seeds), each tested on
  held-apart procedural subjects, held-apart Bandai-Namco clips and the CMU clips (../shared/data/mocap).
Every training step is an `egopose fit` / `test` / `evaluate` run: the demo's and the motion experiment's in a
subprocess each, exactly as a user runs it; table2's and mixing's (tens of short runs) through the same entry
point in one interpreter.
"""

from __future__ import annotations

import argparse
import functools
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import InputError
from .models.losses import LossWeights
from .recipes.synthetic import generate
from .report import PAPER_TABLE2, format_table2, markdown_table, normalize_results
from .seed_stats import VERDICT_RULE, bar_figure, fmt_mean_std, fmt_per_seed, mean_std, paired
from .skeleton import JOINTS

CONF = Path(__file__).resolve().parents[2] / "conf"
MOCAP = Path(__file__).resolve().parents[3] / "shared" / "data" / "mocap"  # ../shared beside the checkout


def _conf(name: str) -> str:
    path = CONF / name
    if not path.exists():
        raise FileNotFoundError(f"config {path} not found (run from a checkout of egopose_pl)")
    return str(path)


def egopose(*args: str, in_process: bool = False) -> None:
    """Run one `egopose` command, in a subprocess (as a user types it) or, with in_process, through the same
    entry point (egopose_pl.cli.main) in this interpreter, which saves each run the ~10 s of imports (the
    experiments' many short runs); raise with the command line when it fails."""
    print("\n$ egopose " + " ".join(map(str, args)), flush=True)
    if in_process:
        from .cli import main
        try:
            main(list(map(str, args)))
            code = 0
        except SystemExit as e:  # tool commands exit with their status, LightningCLI on a bad argument
            code = e.code or 0
    else:
        code = subprocess.run([sys.executable, "-m", "egopose_pl", *map(str, args)]).returncode
    if code != 0:
        raise RuntimeError(f"command failed (exit {code}): egopose {' '.join(map(str, args))}")


def fit_and_test(job: str, data: str, root: Path, shards_root: Path, *overrides: str, in_process: bool = False) -> dict:
    """`egopose fit` then `egopose test` on the best checkpoint; returns the run's results.json."""
    egopose("fit", *_job_args(job, data, root, shards_root, *overrides), in_process=in_process)
    return test_only(job, data, root, shards_root, root / "checkpoints" / "best.ckpt", *overrides,
                     in_process=in_process)


def test_only(job: str, data: str, root: Path, shards_root: Path, checkpoint: Path, *overrides: str,
              in_process: bool = False) -> dict:
    """`egopose test` of `checkpoint` on the test sources of `data`, writing into `root`; its results.json."""
    egopose("test", *_job_args(job, data, root, shards_root, *overrides), "--ckpt_path", str(checkpoint),
            in_process=in_process)
    return json.loads((root / "results.json").read_text())


def _job_args(job: str, data: str, root: Path, shards_root: Path, *overrides: str) -> list[str]:
    return ["--config", _conf(job), "--config", _conf(data), "--shards_root", str(shards_root),
            "--trainer.default_root_dir", str(root), *overrides]


def _no_progress_bar(quiet: bool) -> list[str]:
    return ["--trainer.enable_progress_bar", "false"] if quiet else []


def demo(out: Path, subjects: int = 10, frames: int = 100, pose_subjects: int = 20, pose_frames: int = 1000,
         lifting_epochs: int = 4, heatmap_epochs: int = 8, finetune_epochs: int = 2, e2e_epochs: int = 1,
         workers: int = 2, quiet: bool = False, extra: Sequence[str] = (), seed: int = 0) -> dict[str, Path]:
    """The paper's chain on synthetic data: the lifter pre-trained pose-only -> the heatmap stage -> its
    heatmaps written over the rendered frames (`egopose heatmaps`) -> the lifter fine-tuned on them -> end to
    end. The lifter is fine-tuned on the stage-1 maps of a second rendered set of `subjects` (synthetic_heldout)
    that stage 1 never trained on, so its training maps are as good as a test frame's. Four 3D figures on the
    same rendered test frames (the lifter on label heatmaps, on stage-1 heatmaps before and after fine-tuning,
    end to end) and PCK before / after end-to-end training. `seed`: the data's subjects (every set) and every
    run's initialisation and order (--seed_everything, --data.seed). Returns the paths of the report and the
    checkpoints. `extra`: CLI arguments appended to every `egopose fit` / `test`. Rerunning into the same `out`
    skips the steps that finished (their results.json; delete `out` to start over)."""
    start = time.time()
    shards = out / "data"
    print(f"[demo] generating synthetic data under {shards}", flush=True)
    generate(shards / "synthetic", subjects, frames, seed=3 * seed, workers=workers)
    generate(shards / "synthetic_pose", pose_subjects, pose_frames, seed=3 * seed + 1, pose_only=True, workers=workers)
    generate(shards / "synthetic_heldout", subjects, frames, seed=3 * seed + 2, workers=workers)
    extra = [*_no_progress_bar(quiet), "--seed_everything", str(seed), "--data.seed", str(seed), *extra]
    lifting_ckpt = out / "lifting" / "checkpoints" / "best.ckpt"
    heatmap_ckpt = out / "heatmap" / "checkpoints" / "best.ckpt"
    finetuned_ckpt = out / "lifting_finetuned" / "checkpoints" / "best.ckpt"
    cached(out / "lifting", fit_and_test, "lifting_cpu.yaml", "data/synthetic_pose.yaml", out / "lifting", shards,
           "--trainer.max_epochs", str(lifting_epochs), *extra)
    heatmap = cached(out / "heatmap", fit_and_test, "heatmap_cpu.yaml", "data/synthetic.yaml", out / "heatmap", shards,
                     "--trainer.max_epochs", str(heatmap_epochs), *extra)
    for folder in ("synthetic", "synthetic_heldout"):
        egopose("heatmaps", str(heatmap_ckpt), str(shards / folder), "--out", str(shards / f"{folder}_stage1"))
    on_labels = cached(out / "lifting_on_labels", test_only, "lifting_cpu.yaml", "data/synthetic.yaml",
                       out / "lifting_on_labels", shards, lifting_ckpt, *extra)
    on_stage1 = cached(out / "lifting_on_stage1", test_only, "lifting_cpu.yaml", "data/synthetic_stage1.yaml",
                       out / "lifting_on_stage1", shards, lifting_ckpt, *extra)
    finetuned = cached(out / "lifting_finetuned", fit_and_test, "lifting_cpu.yaml",
                       "data/synthetic_stage1_heldout.yaml",
                       out / "lifting_finetuned", shards, "--model.init_args.lifter_checkpoint", str(lifting_ckpt),
                       "--trainer.max_epochs", str(finetune_epochs), *extra)
    e2e = cached(out / "end_to_end", fit_and_test, "end_to_end_cpu.yaml", "data/synthetic.yaml", out / "end_to_end",
                 shards, "--trainer.max_epochs", str(e2e_epochs), "--model.init_args.heatmap_checkpoint",
                 str(heatmap_ckpt), "--model.init_args.lifter_checkpoint", str(finetuned_ckpt), *extra)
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


def cached(root: Path, run, *args) -> dict:
    """`root`/results.json when an earlier run of the experiment finished this step (a rerun skips it), else
    run(*args)'s results."""
    done = root / "results.json"
    if done.exists():
        try:
            return json.loads(done.read_text())
        except json.JSONDecodeError as e:  # a run killed while writing it: that step is not finished
            print(f"{done}: unreadable ({e}), running the step again", flush=True)
    return run(*args)


def drop_resume_checkpoint(root: Path) -> None:
    """Delete `root`/checkpoints/last.ckpt of a finished run that has its best.ckpt: last.ckpt only resumes an
    unfinished run, and an experiment's tens of runs would otherwise hold twice the disk (GB at default sizes)."""
    checkpoints = root / "checkpoints"
    if (checkpoints / "best.ckpt").exists():
        (checkpoints / "last.ckpt").unlink(missing_ok=True)


class RunLog:
    """One progress line per run: `[name] i/total what: MPJPE mm or PCK (seconds)`; each run's seconds kept in
    the `ledger` JSON {run folder: seconds}, so a resumed experiment still reports what its runs cost."""

    def __init__(self, name: str, total: int, ledger: Path):
        self.name, self.total, self.done, self.ledger = name, total, 0, ledger
        self.seconds: dict[str, float] = json.loads(ledger.read_text()) if ledger.exists() else {}

    def __call__(self, what: str, run, *args) -> dict:
        """run(*args, in_process=True) (fit_and_test or test_only, their third argument the run folder) unless
        cached."""
        start, ran = time.time(), []

        def timed(*a):
            ran.append(True)
            return run(*a, in_process=True)

        results = normalize_results(cached(args[2], timed, *args))
        elapsed = time.time() - start
        if ran:
            self.record(Path(args[2]), elapsed)
        self.done += 1
        value = results.get("mpjpe_mm") if results.get("mpjpe_mm") is not None else results.get("pck")
        print(f"[{self.name}] {self.done}/{self.total} {what}: {value:.3f} ({elapsed:.0f} s)", flush=True)
        return results

    def record(self, root: Path, seconds: float) -> None:
        """A run in folder `root` finished in `seconds`: into the ledger; its resume checkpoint dropped."""
        drop_resume_checkpoint(root)
        self.seconds[str(root)] = seconds
        self.ledger.parent.mkdir(parents=True, exist_ok=True)
        self.ledger.write_text(json.dumps(self.seconds, indent=1) + "\n")

    def timing(self, invocation_seconds: float) -> str:
        """A sentence for the report: the runs' minutes summed over every invocation, and this invocation's."""
        return (f"its {len(self.seconds)} training / test runs took {sum(self.seconds.values()) / 60:.1f} min in all "
                f"(`{self.ledger.name}`, summed over the invocations that ran them), this invocation "
                f"{invocation_seconds / 60:.1f} min with data generation")


def same_size(out: Path, size: dict) -> None:
    """Record the experiment's `size` (its options but the seeds: more seeds only add runs) in
    `out`/experiment.json, or, resuming, refuse a different one: a rerun skips finished runs by folder, so runs of
    two sizes would otherwise be reported together."""
    path = out / "experiment.json"
    if path.exists():
        before = json.loads(path.read_text())
        if before != size:
            changed = ", ".join(f"{k} {before.get(k)!r} -> {size.get(k)!r}" for k in sorted(set(before) | set(size))
                                if before.get(k) != size.get(k))
            raise InputError(f"{out} holds runs of another size ({changed}; {path}): pass another --out, or delete it")
        return
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(size, indent=1) + "\n")


def _generate(experiment: str, shards: Path, workers: int, **sets: tuple[int, int, int]) -> Path:
    """Generate each named set {folder: (subjects, frames per subject, seed)} under `shards` (resumable); a
    folder named synthetic_pose is pose-only, the others are rendered with images. Returns `shards`."""
    print(f"[{experiment}] generating synthetic data under {shards}", flush=True)
    for folder, (subjects, frames, seed) in sets.items():
        generate(shards / folder, subjects, frames, seed=seed, pose_only=folder == "synthetic_pose",
                 workers=workers)
    return shards


def _sources(name: str, root: Path, split: str, **kw) -> list[dict]:
    return [{"name": name, "shards": [str(root / f"{split}-*.tar")], **kw}]


LIFTER_NAMES = {"coordinate": "Martinez-style (2D coords)", "single": "single-branch", "dual": "dual-branch"}
LAMBDA_HM_SWEEP = (0.0, 1e-4, 1e-2)  # besides the default LossWeights.lambda_hm, 1e-3


def table2(out: Path, seeds: int = 3, detector_subjects: int = 8, subjects: int = 10, frames: int = 100,
           pose_subjects: int = 20, pose_frames: int = 1000, lifting_epochs: int = 3, finetune_epochs: int = 1,
           workers: int = 2, quiet: bool = True, extra: Sequence[str] = (), command: str | None = None) -> Path:
    """The paper's Table 2 on stage-1 heatmaps. A heatmap stage (conf/heatmap_cpu.yaml, seed 0, the arms'
    common detector) trained on `detector_subjects` rendered subjects; its heatmaps written over `subjects`
    other rendered subjects; per seed and lifter kind (coordinate / single / dual): pose-only pre-training
    (conf/lifting_cpu.yaml, detector-like maps without a depth cue), then fine-tuning on the stage-1 maps of
    those subjects' training frames (conf/data/synthetic_stage1.yaml), tested on the stage-1 maps of their test
    subjects; the dual branch's lambda_hm swept in that fine-tuning. Lifter budgets: `lifting_epochs` and
    `finetune_epochs` x 100 steps of batch 32. Controls: each kind pose-only with the old
    depth-driven sigma (density_prob 1) against the new corruption, on pose-only test frames, so the depth
    leak's size is measured; and each pose-only lifter on stage-1 test maps without fine-tuning. Same data,
    steps and batch for every arm; seeds 0..seeds-1 vary initialisation and data order. Writes report.md,
    results.json (every arm, every seed) and figures/ under `out`; rerunning skips finished runs."""
    start = time.time()
    same_size(out, dict(experiment="table2", detector_subjects=detector_subjects, subjects=subjects,
                        frames=frames, pose_subjects=pose_subjects, pose_frames=pose_frames,
                        lifting_epochs=lifting_epochs, finetune_epochs=finetune_epochs, extra=list(extra)))
    shards = _generate("table2", out / "data", workers, detector=(detector_subjects, frames, 20),
                       synthetic=(subjects, frames, 21), synthetic_pose=(pose_subjects, pose_frames, 22))
    extra = [*_no_progress_bar(quiet), *extra]
    kinds = list(LIFTER_NAMES)
    log = RunLog("table2", 1 + seeds * (4 * len(kinds) + len(LAMBDA_HM_SWEEP)), out / "run_seconds.json")
    detector = out / "detector"
    detector_ckpt = detector / "checkpoints" / "best.ckpt"
    pck = log("heatmap stage (test PCK on the lifters' test subjects)", fit_and_test,
              "heatmap_cpu.yaml", "data/synthetic.yaml", detector, shards,
              "--data.train_sources", json.dumps(_sources("detector", shards / "detector", "train", weight=1.0,
                                                          augmentation="fisheye", use_3d=True)),
              "--data.val_sources", json.dumps(_sources("detector", shards / "detector", "val", augmentation="none")),
              *extra)["pck"]
    egopose("heatmaps", str(detector_ckpt), str(shards / "synthetic"), "--out", str(shards / "synthetic_stage1"),
            in_process=True)
    arms: dict[str, dict[int, float]] = {}
    results: dict[str, dict[str, dict]] = {}

    def record(arm: str, seed: int, res: dict) -> None:
        arms.setdefault(arm, {})[seed] = res["mpjpe_mm"]
        results.setdefault(arm, {})[str(seed)] = res

    for seed in range(seeds):
        seeded = ["--seed_everything", str(seed), "--data.seed", str(seed), *extra]
        for kind in kinds:
            name, runs = LIFTER_NAMES[kind], out / f"seed{seed}" / kind
            lifter = ["--model.init_args.lifter.kind", kind, *seeded]
            for density, tag in ((1.0, "old depth-driven sigma"), (0.0, "new corruption")):
                record(f"{name}: pose-only, {tag}", seed, log(
                    f"seed {seed} {name} pose-only, {tag}", fit_and_test, "lifting_cpu.yaml",
                    "data/synthetic_pose.yaml", runs / f"pose_only_density{density:g}", shards, *lifter,
                    "--data.corruption.density_prob", str(density), "--trainer.max_epochs", str(lifting_epochs)))
            pretrained = runs / "pose_only_density0" / "checkpoints" / "best.ckpt"
            record(f"{name}: pose-only, on stage-1 heatmaps", seed, log(
                f"seed {seed} {name} pose-only on stage-1 heatmaps", test_only, "lifting_cpu.yaml",
                "data/synthetic_stage1.yaml", runs / "pose_only_on_stage1", shards, pretrained, *lifter))
            for lambda_hm in (LossWeights.lambda_hm, *LAMBDA_HM_SWEEP) if kind == "dual" else (None,):
                suffix = "" if lambda_hm in (None, LossWeights.lambda_hm) else f", lambda_hm {lambda_hm:g}"
                weight = [] if lambda_hm is None else ["--model.init_args.loss.lambda_hm", str(lambda_hm)]
                record(f"{name}: fine-tuned on stage-1 heatmaps{suffix}", seed, log(
                    f"seed {seed} {name} fine-tuned on stage-1 heatmaps{suffix}", fit_and_test, "lifting_cpu.yaml",
                    "data/synthetic_stage1.yaml", runs / f"finetuned{suffix.replace(', lambda_hm ', '_lambda_hm')}",
                    shards, *lifter, *weight, "--model.init_args.lifter_checkpoint", str(pretrained),
                    "--trainer.max_epochs", str(finetune_epochs)))
    return _table2_report(out, arms, results, pck, seeds, log, time.time() - start,
                          command or f"egopose experiment table2 --out {out} --seeds {seeds}")


def _table2_report(out: Path, arms: dict, results: dict, pck: float, seeds: int, log: RunLog, seconds: float,
                   command: str) -> Path:
    claims = []
    for condition in ("fine-tuned on stage-1 heatmaps", "pose-only, on stage-1 heatmaps", "pose-only, new corruption"):
        coord, single, dual = (f"{name}: {condition}" for name in LIFTER_NAMES.values())
        claims += [paired(dual, single, arms), paired(dual, coord, arms), paired(single, coord, arms)]
    dual = f"{LIFTER_NAMES['dual']}: fine-tuned on stage-1 heatmaps"
    for name in LIFTER_NAMES.values():
        claims.append(paired(f"{name}: pose-only, old depth-driven sigma", f"{name}: pose-only, new corruption", arms))
        claims.append(paired(f"{name}: fine-tuned on stage-1 heatmaps", f"{name}: pose-only, on stage-1 heatmaps",
                             arms))
    claims += [paired(f"{dual}, lambda_hm {v:g}", dual, arms) for v in LAMBDA_HM_SWEEP]
    figure = bar_figure(out / "figures" / "table2.png", arms, f"Table 2 on stage-1 heatmaps, synthetic data: bar "
                        f"the mean over {seeds} seeds, whisker the std, dots the seeds")

    def mean_of(arm: str, key: str) -> str:
        return fmt_mean_std([results[arm][s][key] for s in results[arm]])

    table = markdown_table(["arm", "MPJPE per seed", "MPJPE", "upper", "lower", "PA-MPJPE"],
                           [[arm, fmt_per_seed(arms[arm].values()),
                             *(mean_of(arm, k) for k in ("mpjpe_mm", "upper_mm", "lower_mm", "pa_mpjpe_mm"))]
                            for arm in arms])
    report = out / "report.md"
    report.write_text(
        "# Table 2 on stage-1 heatmaps (synthetic data, CPU-sized models, mm, Neck-relative)\n\n"
        f"`{command}`: {log.timing(seconds)}. Heatmap stage "
        f"(the common detector) test PCK@0.1 on the lifters' test subjects: {pck:.3f}. Mean +- std over seeds "
        f"0..{seeds - 1}.\n\n" + table + "\n\n## Paired differences (per seed, a - b)\n\n"
        + VERDICT_RULE + "\n\n" + "".join(f"- {c.line()}\n" for c in claims)
        + f"\n![table2]({figure.relative_to(out)})\n\nThe paper (xR-EgoPose test set):\n\n"
        + format_table2(PAPER_TABLE2))
    (out / "results.json").write_text(json.dumps({
        "seeds": seeds, "run_minutes": sum(log.seconds.values()) / 60, "invocation_minutes": seconds / 60,
        "detector_pck": pck, "arms": results,
        "claims": [c.as_dict() for c in claims]}, indent=1) + "\n")
    return report


MIXING_ARMS = {
    "3D half": ("3d_half", 1),
    "3D half + 2D-only half": ("mixed", 2),
    "3D half, the mixed arm's steps": ("3d_half_long", 2),
}  # arm -> (run folder, step multiple of the base budget)


def mixing(out: Path, seeds: int = 3, subjects: int = 10, subjects_2d: int = 8, frames: int = 100,
           pose_subjects: int = 20, pose_frames: int = 1000, heatmap_epochs: int = 3, e2e_epochs: int = 1,
           image_size: int = 160, workers: int = 2, quiet: bool = True, extra: Sequence[str] = (),
           command: str | None = None) -> Path:
    """2D-only samples through the images, the paper's egocentric protocol on synthetic data. The training
    subjects with 3D (`subjects` rendered, ~70% of them train) and as many other rendered training subjects
    with their 2D labels only (`subjects_2d`, their train split; use_3d false, so lambda_p is 0 for them).
    Per seed: a pose-only dual lifter (conf/lifting_cpu.yaml), then per arm a heatmap stage
    (conf/heatmap_cpu.yaml) and end to end (conf/end_to_end_cpu.yaml) from it and the lifter:
    - "3D half": both stages on the 3D subjects alone (`heatmap_epochs` x 50 and `e2e_epochs` x 40 steps);
    - "3D half + 2D-only half": both stages on both halves at weight 0.5 each and twice the steps, so the 3D
      samples seen (and the 3D half's images) equal the first arm's in expectation;
    - "3D half, the mixed arm's steps": the 3D subjects alone with the doubled steps, the control that
      separates more steps from more 2D labels.
    Every run at `image_size` px (the CPU configs' 256 costs ~2.5x the time). Tested on the 3D subjects' test
    split: end-to-end MPJPE, the heatmap stage's and the end-to-end PCK.
    Writes report.md, results.json (every arm, every seed) and figures/; rerunning skips finished runs."""
    start = time.time()
    same_size(out, dict(experiment="mixing", subjects=subjects, subjects_2d=subjects_2d, frames=frames,
                        pose_subjects=pose_subjects, pose_frames=pose_frames, heatmap_epochs=heatmap_epochs,
                        e2e_epochs=e2e_epochs, image_size=image_size, extra=list(extra)))
    shards = _generate("mixing", out / "data", workers, synthetic=(subjects, frames, 30),
                       only_2d=(subjects_2d, frames, 31), synthetic_pose=(pose_subjects, pose_frames, 32))
    extra = ["--data.image_size", str(image_size), *_no_progress_bar(quiet), *extra]
    with_3d = _sources("synthetic", shards / "synthetic", "train", augmentation="fisheye", use_3d=True)
    only_2d = _sources("only_2d", shards / "only_2d", "train", augmentation="fisheye", use_3d=False)
    train = {"3d_half": with_3d, "3d_half_long": with_3d,
             "mixed": [dict(with_3d[0], weight=0.5), dict(only_2d[0], weight=0.5)]}
    log = RunLog("mixing", seeds * (1 + 2 * len(MIXING_ARMS)), out / "run_seconds.json")
    mpjpe: dict[str, dict[int, float]] = {}
    pck: dict[str, dict[int, float]] = {}
    results: dict[str, dict[str, dict]] = {}
    for seed in range(seeds):
        seeded = ["--seed_everything", str(seed), "--data.seed", str(seed), *extra]
        lifter = out / f"seed{seed}" / "lifter"
        log(f"seed {seed} pose-only lifter", fit_and_test, "lifting_cpu.yaml", "data/synthetic_pose.yaml", lifter,
            shards, *seeded)
        for arm, (folder, times) in MIXING_ARMS.items():
            runs = out / f"seed{seed}" / folder
            sources = ["--data.train_sources", json.dumps(train[folder])]
            stage1 = log(f"seed {seed} {arm}: heatmap stage", fit_and_test, "heatmap_cpu.yaml", "data/synthetic.yaml",
                         runs / "heatmap", shards, *sources, "--trainer.max_epochs", str(heatmap_epochs * times),
                         *seeded)
            e2e = log(f"seed {seed} {arm}: end to end", fit_and_test, "end_to_end_cpu.yaml", "data/synthetic.yaml",
                      runs / "end_to_end", shards, *sources, "--trainer.max_epochs", str(e2e_epochs * times),
                      "--model.init_args.heatmap_checkpoint", str(runs / "heatmap" / "checkpoints" / "best.ckpt"),
                      "--model.init_args.lifter_checkpoint", str(lifter / "checkpoints" / "best.ckpt"), *seeded)
            mpjpe.setdefault(arm, {})[seed] = e2e["mpjpe_mm"]
            pck.setdefault(f"{arm}: heatmap stage", {})[seed] = stage1["pck"]
            pck.setdefault(f"{arm}: end to end", {})[seed] = e2e["pck"]
            results.setdefault(arm, {})[str(seed)] = {"heatmap stage": stage1, "end to end": e2e}
    return _mixing_report(out, mpjpe, pck, results, seeds, log, time.time() - start,
                          command or f"egopose experiment mixing --out {out} --seeds {seeds}")


def _mixing_report(out: Path, mpjpe: dict, pck: dict, results: dict, seeds: int, log: RunLog, seconds: float,
                   command: str) -> Path:
    base, mixed, long = MIXING_ARMS
    as_pck = {"metric": "PCK@0.1", "unit": "", "digits": 3}
    claims = [paired(mixed, base, mpjpe), paired(mixed, long, mpjpe), paired(long, base, mpjpe)]
    for part in ("heatmap stage", "end to end"):
        claims += [paired(f"{a}: {part}", f"{b}: {part}", pck, **as_pck) for a, b in ((mixed, base), (mixed, long))]
    figures = [bar_figure(out / "figures" / "mixing_mpjpe.png", mpjpe, f"End-to-end MPJPE ({seeds} seeds)"),
               bar_figure(out / "figures" / "mixing_pck.png", pck, f"PCK@0.1 ({seeds} seeds)", ylabel="PCK@0.1")]

    def cells(values: dict[int, float], digits: int) -> list[str]:
        return [fmt_per_seed(values.values(), digits), fmt_mean_std(list(values.values()), digits)]

    table = markdown_table(["arm", "MPJPE per seed", "MPJPE", "heatmap-stage PCK per seed", "PCK",
                            "end-to-end PCK per seed", "PCK"],
                           [[arm, *cells(mpjpe[arm], 1), *cells(pck[f"{arm}: heatmap stage"], 3),
                             *cells(pck[f"{arm}: end to end"], 3)] for arm in mpjpe])
    report = out / "report.md"
    report.write_text(
        "# 2D-only samples through the images (synthetic data, CPU-sized models)\n\n"
        f"`{command}`: {log.timing(seconds)}. End-to-end MPJPE (mm, "
        "Neck-relative) and PCK@0.1 on the 3D subjects' test frames, per seed and mean +- std.\n\n"
        + table + "\n\n## Paired differences (per seed, a - b)\n\n"
        + VERDICT_RULE + "\n\n" + "".join(f"- {c.line()}\n" for c in claims) + "\n"
        + "".join(f"![{f.stem}]({f.relative_to(out)})\n" for f in figures)
        + "\nThe paper (Table 4, xR-EgoPose test set): 68.0 mm without, 64.0 mm with the extra 2D data.\n")
    (out / "results.json").write_text(json.dumps({
        "seeds": seeds, "run_minutes": sum(log.seconds.values()) / 60, "invocation_minutes": seconds / 60,
        "arms": results, "claims": [c.as_dict() for c in claims]},
        indent=1) + "\n")
    return report


# -- stereo: one view against both ----------------------------------------------------------------------
STEREO_ARMS = {  # arm -> (run folder, the view a mono lifter reads (None: the two-view lifter reads both), lambda_hm)
    "mono, left view": ("left", "left", LossWeights.lambda_hm),
    "mono, right view": ("right", "right", LossWeights.lambda_hm),
    "stereo, both views": ("stereo", None, LossWeights.lambda_hm),
    # the controls: the two-view reconstruction term sums twice the mono one's cells (halved, it weighs the same
    # per sample), and the mono lifter with the same halved weight (the weight's own effect)
    "stereo, lambda_hm halved": ("stereo_lambda_hm_halved", None, LossWeights.lambda_hm / 2),
    "mono, left view, lambda_hm halved": ("left_lambda_hm_halved", "left", LossWeights.lambda_hm / 2),
}
BODY_PARTS = {  # body part -> its joints (skeleton.JOINTS)
    "head, neck": ("Head", "Neck"), "shoulders, elbows": ("LeftArm", "RightArm", "LeftForeArm", "RightForeArm"),
    "hands": ("LeftHand", "RightHand"), "hips, knees": ("LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg"),
    "feet, toes": ("LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase"),
    "wearer's left": tuple(n for n in JOINTS if n.startswith("Left")),
    "wearer's right": tuple(n for n in JOINTS if n.startswith("Right")),
}


def stereo(out: Path, seeds: int = 3, subjects: int = 20, frames: int = 1000, epochs: int = 4, workers: int = 2,
           quiet: bool = True, extra: Sequence[str] = (), command: str | None = None) -> Path:
    """One fisheye against the glasses' two (the synthetic stereo rig, pose-only): on the same generated stereo
    subjects (`--rig stereo --pose-only`), the dual-branch lifter (conf/lifting_cpu.yaml) reading one view as a
    mono sample (left, or right: its 2D, the 3D in its camera frame) against the two-view lifter
    (conf/lifting_stereo_cpu.yaml: both views' maps stacked, the 3D in the device frame). Controls for the
    reconstruction term (the two-view one sums twice the cells): both the two-view and the left-view lifter with
    lambda_hm halved, a 2 x 2 of views and weight. Neck-relative MPJPE is the same in any rigid frame the
    prediction and the truth share, so the frames compare. Same frames, steps (`epochs` x 100 of batch 32),
    corruption and augmentation profile for every arm; seeds 0..seeds-1 vary initialisation and data order.
    Tested on the held-apart test subjects, per body part (BODY_PARTS). Writes report.md, results.json (every arm,
    every seed) and figures/ under `out`; rerunning skips finished runs."""
    start = time.time()
    same_size(out, dict(experiment="stereo", subjects=subjects, frames=frames, epochs=epochs, extra=list(extra)))
    shards = out / "data"
    print(f"[stereo] generating synthetic data under {shards}", flush=True)
    generate(shards / "synthetic_stereo_pose", subjects, frames, seed=40, pose_only=True, workers=workers,
             rig="stereo")
    extra = [*_no_progress_bar(quiet), "--trainer.max_epochs", str(epochs), *extra]
    root = shards / "synthetic_stereo_pose"
    log = RunLog("stereo", seeds * len(STEREO_ARMS), out / "run_seconds.json")
    mpjpe: dict[str, dict[int, float]] = {}
    results: dict[str, dict[str, dict]] = {}
    for seed in range(seeds):
        for arm, (folder, view, lambda_hm) in STEREO_ARMS.items():
            runs = out / f"seed{seed}" / folder
            if view is None:  # the two-view config layered over the mono one, its default_root_dir set back
                args = ["--config", _conf("lifting_stereo_cpu.yaml"), "--trainer.default_root_dir", str(runs)]
            else:  # the data config's sources, each reading that one view
                args = []
                for split in ("train", "val", "test"):
                    kind = {"augmentation": "fisheye", "use_3d": True} if split == "train" else {"augmentation": "none"}
                    args += [f"--data.{split}_sources",
                             json.dumps(_sources("synthetic_stereo_pose", root, split, view=view, **kind))]
            res = log(f"seed {seed} {arm}", fit_and_test, "lifting_cpu.yaml", "data/synthetic_stereo_pose.yaml",
                      runs, shards, *args, "--model.init_args.loss.lambda_hm", str(lambda_hm),
                      "--seed_everything", str(seed), "--data.seed", str(seed), *extra)
            mpjpe.setdefault(arm, {})[seed] = res["mpjpe_mm"]
            results.setdefault(arm, {})[str(seed)] = res
    return _stereo_report(out, mpjpe, results, seeds, log, time.time() - start,
                          command or f"egopose experiment stereo --out {out} --seeds {seeds}")


def _stereo_report(out: Path, mpjpe: dict, results: dict, seeds: int, log: RunLog, seconds: float,
                   command: str) -> Path:
    parts = {part: {arm: {int(s): float(np.mean([r["per_joint"][j] for j in joints]))
                          for s, r in per_seed.items()} for arm, per_seed in results.items()}
             for part, joints in BODY_PARTS.items()}
    left, right, both, both_half, left_half = STEREO_ARMS
    claims = [paired(a, b, mpjpe) for a, b in ((both, left), (both, right), (left, right), (both_half, left_half),
                                               (both_half, both), (left_half, left), (both_half, left))]
    # the interaction: does halving lambda_hm change the two-view lifter's error more than the mono one's?
    drops = {f"{full}, halving lambda_hm": {s: mpjpe[half][s] - mpjpe[full][s] for s in mpjpe[full]}
             for full, half in ((both, both_half), (left, left_half))}
    claims.append(paired(*drops, drops, metric="MPJPE change"))
    claims += [paired(a, b, per_arm, metric=f"MPJPE, {part}") for part, per_arm in parts.items()
               for a, b in ((both, left), (both, right), (both_half, left_half))]
    figure = bar_figure(out / "figures" / "stereo.png", mpjpe, f"One view against two ({seeds} seeds)")
    table = markdown_table(["arm", "MPJPE per seed", "MPJPE", *parts],
                           [[arm, fmt_per_seed(mpjpe[arm].values()), fmt_mean_std(list(mpjpe[arm].values())),
                             *(fmt_mean_std(list(parts[p][arm].values())) for p in parts)] for arm in mpjpe])
    report = out / "report.md"
    report.write_text(
        "# One fisheye against the glasses' two (synthetic stereo rig, pose-only lifters, CPU-sized)\n\n"
        f"`{command}`: {log.timing(seconds)}. MPJPE (mm, Neck-relative) on the test subjects, per seed and "
        "mean +- std, per body part.\n\n" + table + "\n\n## Paired differences (per seed, a - b)\n\n"
        + VERDICT_RULE + "\n\n" + "".join(f"- {c.line()}\n" for c in claims)
        + f"\n![stereo]({figure.relative_to(out)})\n")
    (out / "results.json").write_text(json.dumps({
        "seeds": seeds, "run_minutes": sum(log.seconds.values()) / 60, "invocation_minutes": seconds / 60,
        "arms": results, "body_parts_mm": parts, "claims": [c.as_dict() for c in claims]}, indent=1) + "\n")
    return report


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
            raise InputError(f"{mocap / corpus}: motion corpus not found (see results/motion.md)")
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


def _motion_figure(path: Path, table: dict[str, dict[str, list[float]]]) -> None:
    """Grouped bars: MPJPE (mm) per test set, one bar per arm, mean with the seeds' std as error bars."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 3.6), dpi=110)
    ax = fig.add_subplot()
    width = 0.8 / len(table)
    for k, (arm, per_set) in enumerate(table.items()):
        x = np.arange(len(per_set)) + (k - (len(table) - 1) / 2) * width
        values = list(per_set.values())
        ax.bar(x, [mean_std(v)[0] for v in values], width, yerr=[mean_std(v)[1] for v in values],
               label=arm, capsize=3)
    ax.set_xticks(np.arange(len(MOTION_TESTS)), list(MOTION_TESTS))
    ax.set_ylabel("MPJPE (mm)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)


def motion(out: Path, subjects: int = 40, frames: int = 160, epochs: int = 2, batches: int = 100, seeds: int = 3,
           batch_size: int = 32, image_size: int = 256, workers: int = 2, mocap: Path = MOCAP,
           quiet: bool = True, command: str | None = None) -> Path:
    """The lifter (lifting_cpu.yaml, pose-only) trained on each MOTION_ARMS arm with `seeds` seeds and the same
    budget (epochs x batches x batch_size), each tested on every MOTION_TESTS set (`egopose evaluate --set`).
    Seeds vary initialisation and data order. Resumable: a run whose three results exist is kept. Writes
    report.md (headed by `command`), results.json and figures/motion.png into `out`; returns the report's path."""
    start = time.time()
    same_size(out, dict(experiment="motion", subjects=subjects, frames=frames, epochs=epochs, batches=batches,
                        batch_size=batch_size, image_size=image_size, mocap=str(mocap)))
    shards = out / "data"
    data = _motion_data(shards, Path(mocap), subjects, frames, workers)
    common = ["--trainer.max_epochs", str(epochs), "--data.batches_per_epoch", str(batches),
              "--data.batch_size", str(batch_size), "--data.image_size", str(image_size), "--data.num_workers", "1",
              *_no_progress_bar(quiet)]
    runs = [(arm, seed) for seed in range(seeds) for arm in MOTION_ARMS]
    log = RunLog("motion", len(runs), out / "run_seconds.json")  # its ledger and timing (motion prints its own lines)
    table: dict[str, dict[str, list[float]]] = {arm: {t: [] for t in MOTION_TESTS} for arm in MOTION_ARMS}
    for done, (arm, seed) in enumerate(runs, 1):
        root = out / "runs" / arm.replace(" + ", "_and_").replace(" ", "_") / f"seed{seed}"
        results = {t: root / "eval" / t.replace(" ", "_") / "results.json" for t in MOTION_TESTS}
        if not all(p.exists() for p in results.values()):
            run_start = time.time()
            checkpoint = root / "checkpoints" / "best.ckpt"
            if not checkpoint.exists():
                shutil.rmtree(root, ignore_errors=True)  # an interrupted fit starts again
                sources = [{"name": d, "shards": [str(shards / d / "train-*.tar")], "augmentation": "fisheye",
                            "use_3d": True, "weight": 1.0 / len(MOTION_ARMS[arm])} for d in MOTION_ARMS[arm]]
                val = [{"name": d, "shards": [str(shards / d / "val-*.tar")], "augmentation": "none"}
                       for d in MOTION_ARMS[arm]]
                egopose("fit", *_job_args("lifting_cpu.yaml", "data/synthetic_pose.yaml", root, shards),
                        "--seed_everything", str(seed), "--data.seed", str(seed),
                        "--data.train_sources", json.dumps(sources), "--data.val_sources", json.dumps(val), *common)
            egopose("evaluate", str(checkpoint), "--out", str(root / "eval"), "--accelerator", "cpu",
                    "--batch-size", str(batch_size),
                    *(a for t, (d, pattern) in MOTION_TESTS.items()
                      for a in ("--set", f"{t.replace(' ', '_')}={shards / d / pattern}")))
            log.record(root, time.time() - run_start)
        for t, path in results.items():
            table[arm][t].append(normalize_results(json.loads(path.read_text()))["mpjpe_mm"])
        elapsed = (time.time() - start) / 60
        print(f"[motion] {done}/{len(runs)} {arm}, seed {seed}: "
              + ", ".join(f"{t} {table[arm][t][-1]:.1f} mm" for t in MOTION_TESTS)
              + f"; {elapsed:.1f} min, ~{elapsed / done * (len(runs) - done):.1f} min left", flush=True)
    per_seed = {t: {arm: dict(enumerate(table[arm][t])) for arm in MOTION_ARMS} for t in MOTION_TESTS}
    claims = {t: [paired(arm, "procedural", per_seed[t]) for arm in MOTION_ARMS if arm != "procedural"]
              for t in MOTION_TESTS}
    config = {"subjects": subjects, "frames": frames, "epochs": epochs, "batches": batches, "seeds": seeds,
              "batch_size": batch_size, "image_size": image_size, "mocap": str(mocap)}
    clips = {name: {split: len(names) for split, names in summary["motion"]["clips"].items()}
             for name, summary in data.items() if "motion" in summary}
    minutes = (time.time() - start) / 60
    (out / "results.json").write_text(json.dumps({
        "config": config, "minutes": minutes, "run_minutes": sum(log.seconds.values()) / 60, "mpjpe_mm": table,
        "clips": clips,
        "claims": {t: [c.as_dict() for c in cs] for t, cs in claims.items()}}, indent=1) + "\n")
    figure = out / "figures" / "motion.png"
    _motion_figure(figure, table)
    sets = list(MOTION_TESTS)
    report = out / "report.md"
    report.write_text("\n".join([
        "# What real motion buys a lifter (dual-branch, pose-only, MPJPE mm)", "",
        f"`{command or f'egopose experiment motion --out {out}'}`: {subjects} subjects x {frames} frames per "
        f"dataset, {epochs} x {batches} steps of batch {batch_size} "
        f"per model at {image_size} px, seeds 0-{seeds - 1}; {log.timing(minutes * 60)}.", "",
        f"Clips per split (train / val / test): Bandai-Namco {'/'.join(str(n) for n in clips['bandai'].values())}; "
        f"CMU: all {clips['cmu']['test']} clips, test only (never trained on).", "",
        "## Mean +- std over seeds (per seed in brackets)", "",
        markdown_table(["trained on", *sets], [[arm, *(f"{fmt_mean_std(per_set[t])} ({fmt_per_seed(per_set[t])})"
                                                      for t in sets)] for arm, per_set in table.items()]), "",
        "## Paired differences to the procedural arm (per seed, a - b; negative = better)", "", VERDICT_RULE, "",
        *(f"- {t}: {c.line()}" for t in sets for c in claims[t]), "",
        f"![MPJPE per test set]({figure.relative_to(out)})", "",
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
    parser.add_argument("--seed", type=int, default=0,
                        help="the generated subjects (every set) and every run's --seed_everything / --data.seed")
    return parser


def demo_main(argv: list[str]) -> int:
    parser = demo_parser()
    cut = argv.index("--") if "--" in argv else len(argv)
    a, extra = parser.parse_args(argv[:cut]), argv[cut + 1:]
    paths = demo(Path(a.out), a.subjects, a.frames, a.pose_subjects, a.pose_frames, a.lifting_epochs,
                 a.heatmap_epochs, a.finetune_epochs, a.e2e_epochs, a.workers, a.quiet, extra, a.seed)
    chain = json.loads(paths["chain"].read_text())
    print("\n[demo] test MPJPE (mm) on the rendered test frames:")
    for name, value in chain["mpjpe_mm"].items():
        print(f"[demo]   {name}: {value:.1f}")
    print(f"[demo] PCK@0.1: heatmap stage {chain['pck']['heatmap stage']:.3f}, "
          f"after end to end {chain['pck']['end to end']:.3f}")
    for name, path in paths.items():
        print(f"[demo] {name}: {path}")
    return 0


QUICK_EXTRA = ["--data.image_size", "64", "--data.batch_size", "4", "--data.batches_per_epoch", "2",
               "--data.num_workers", "0", "--trainer.limit_val_batches", "2"]


def experiment_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="egopose experiment", description="the paper's experiments on synthetic data",
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter, epilog=(
                                         "table2 / mixing: arguments after -- go to every egopose fit / test."))
    parser.add_argument("name", choices=["table2", "mixing", "motion", "stereo"],
                        help="table2: coordinate / single / dual lifter on stage-1 heatmaps, lambda_hm sweep, "
                             "depth-leak controls; mixing: 3D alone vs 3D + 2D-only samples through the images; "
                             "motion: procedural vs real (Bandai-Namco) motion vs both vs the wide families; "
                             "stereo: a lifter on one fisheye (left or right) vs on both views of the glasses")
    parser.add_argument("--out", default=None, help="output folder, runs/<name> when None")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per arm")
    parser.add_argument("--quick", action="store_true", help="a tiny size (64 px, a few steps) for tests")
    parser.add_argument("--subjects", type=int, default=None,
                        help="None: table2 / mixing 10 rendered subjects with 3D (mixing: about 70 percent of them "
                             "train), motion 40 pose-only subjects per dataset, stereo 20 pose-only stereo subjects")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames per subject (None: 100, motion 160, stereo 1000)")
    parser.add_argument("--detector-subjects", type=int, default=8,
                        help="table2: rendered subjects the heatmap stage trains on")
    parser.add_argument("--subjects-2d", type=int, default=8,
                        help="mixing: rendered subjects whose training split gives the 2D-only samples")
    parser.add_argument("--pose-subjects", type=int, default=20, help="table2 / mixing: pose-only lifter subjects")
    parser.add_argument("--pose-frames", type=int, default=1000, help="table2 / mixing: frames per pose-only subject")
    parser.add_argument("--lifting-epochs", type=int, default=3,
                        help="table2: pose-only lifter epochs (x 100 steps)")
    parser.add_argument("--finetune-epochs", type=int, default=1,
                        help="table2: lifter epochs (x 100 steps) on stage-1 heatmaps")
    parser.add_argument("--heatmap-epochs", type=int, default=3,
                        help="mixing: heatmap-stage epochs (x 50 steps) of the base arm, doubled in the others")
    parser.add_argument("--image-size", type=int, default=160, help="mixing: model input side (px) of every run")
    parser.add_argument("--epochs", type=int, default=None,
                        help="motion / stereo: training epochs (x 100 batches) per model (None: motion 2, stereo 4)")
    parser.add_argument("--batches", type=int, default=None, help="motion: training batches per epoch (None: 100)")
    parser.add_argument("--mocap", default=str(MOCAP), help="motion: folder holding bandai1/ and cmu/")
    return parser


def experiment_main(argv: list[str]) -> int:
    parser = experiment_parser()
    cut = argv.index("--") if "--" in argv else len(argv)
    a, extra = parser.parse_args(argv[:cut]), argv[cut + 1:]
    out = Path(a.out or f"runs/{a.name}")
    if a.name == "motion":
        sizes = {k: v for k, v in (("subjects", a.subjects), ("frames", a.frames), ("epochs", a.epochs),
                                   ("batches", a.batches)) if v is not None}
        run = functools.partial(motion, out, **{**(QUICK_MOTION if a.quick else {}), **sizes}, seeds=a.seeds,
                                mocap=Path(a.mocap))
    elif a.name == "stereo":
        size = dict(seeds=a.seeds, subjects=a.subjects or 20, frames=a.frames or 1000, epochs=a.epochs or 4)
        if a.quick:
            size = dict(seeds=2, subjects=3, frames=16, epochs=1)
            extra = [*QUICK_EXTRA, *extra]
        run = functools.partial(stereo, out, **size, extra=extra)
    elif a.name == "table2":
        size = dict(seeds=a.seeds, detector_subjects=a.detector_subjects, subjects=a.subjects or 10,
                    frames=a.frames or 100, pose_subjects=a.pose_subjects, pose_frames=a.pose_frames,
                    lifting_epochs=a.lifting_epochs, finetune_epochs=a.finetune_epochs)
        if a.quick:
            size = dict(seeds=2, detector_subjects=3, subjects=3, frames=4, pose_subjects=3, pose_frames=16,
                        lifting_epochs=1, finetune_epochs=1)
            extra = [*QUICK_EXTRA, *extra]
        run = functools.partial(table2, out, **size, extra=extra)
    else:
        size = dict(seeds=a.seeds, subjects=a.subjects or 10, subjects_2d=a.subjects_2d, frames=a.frames or 100,
                    pose_subjects=a.pose_subjects, pose_frames=a.pose_frames, heatmap_epochs=a.heatmap_epochs,
                    image_size=a.image_size)
        if a.quick:
            size = dict(seeds=2, subjects=3, subjects_2d=3, frames=4, pose_subjects=3, pose_frames=16,
                        heatmap_epochs=1)
            extra = [*QUICK_EXTRA, *extra]
        run = functools.partial(mixing, out, **size, extra=extra)
    try:
        table = run(command=" ".join(["egopose", "experiment", *argv]))
    except InputError as e:  # another size in `out`, a missing corpus or a bad motion file, named
        print(f"egopose experiment {a.name}: {e}", file=sys.stderr)
        return 2
    print(table.read_text())
    print(f"[experiment] report: {table}")
    return 0
