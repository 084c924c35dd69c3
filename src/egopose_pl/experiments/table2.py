"""`egopose experiment table2`: the paper's Table 2 on stage-1 heatmaps (results/table2.md)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Sequence

from ..evaluation.report import PAPER_TABLE2, format_table2, markdown_table
from ..models.losses import LossWeights
from .runner import (
    WHOLE,
    Part,
    RunLog,
    egopose,
    fit_and_test,
    generate_sets,
    made_by_prepare,
    no_progress_bar,
    same_size,
    split_sources,
    test_only,
)
from .stats import VERDICT_RULE, bar_figure, fmt_mean_std, fmt_per_seed, paired

HELP = ("coordinate / single / dual lifter on stage-1 heatmaps, a lambda_hm sweep, depth-leak controls")
OPTIONS = {  # option -> (type, help); defaults: run()'s
    "detector_subjects": (int, "rendered subjects the heatmap stage trains on"),
    "subjects": (int, "rendered subjects whose stage-1 maps the lifters fine-tune and test on"),
    "frames": (int, "frames per rendered subject"),
    "pose_subjects": (int, "pose-only lifter subjects"),
    "pose_frames": (int, "frames per pose-only subject"),
    "lifting_epochs": (int, "pose-only lifter epochs (x 100 steps)"),
    "finetune_epochs": (int, "lifter epochs (x 100 steps) on stage-1 heatmaps"),
}
QUICK = dict(seeds=2, detector_subjects=3, subjects=3, frames=4, pose_subjects=3, pose_frames=16, lifting_epochs=1,
             finetune_epochs=1)
QUICK_ARGS = True  # --quick appends runner.QUICK_EXTRA to every run


LIFTER_NAMES = {"coordinate": "Martinez-style (2D coords)", "single": "single-branch", "dual": "dual-branch"}
LAMBDA_HM_SWEEP = (0.0, 1e-4, 1e-2)  # besides the default LossWeights.lambda_hm, 1e-3


def run(out: Path, seeds: int = 3, detector_subjects: int = 8, subjects: int = 10, frames: int = 100,
           pose_subjects: int = 20, pose_frames: int = 1000, lifting_epochs: int = 3, finetune_epochs: int = 1,
           workers: int = 2, quiet: bool = True, extra: Sequence[str] = (), command: str | None = None,
           part: Part = WHOLE) -> Path | None:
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
    results.json (every arm, every seed) and figures/ under `out`; rerunning skips finished runs. `part`: the data,
    the detector and its maps alone, one seed's runs (no report: runner.Part), or all of it."""
    start = time.time()
    same_size(out, dict(experiment="table2", detector_subjects=detector_subjects, subjects=subjects,
                        frames=frames, pose_subjects=pose_subjects, pose_frames=pose_frames,
                        lifting_epochs=lifting_epochs, finetune_epochs=finetune_epochs, extra=list(extra)), part, seeds)
    shards = generate_sets("table2", out / "data", workers, part, detector=(detector_subjects, frames, 20),
                       synthetic=(subjects, frames, 21), synthetic_pose=(pose_subjects, pose_frames, 22))
    extra = [*no_progress_bar(quiet), *extra]
    kinds = list(LIFTER_NAMES)
    log = RunLog("table2", 1 + len(part.seeds(seeds)) * (4 * len(kinds) + len(LAMBDA_HM_SWEEP)),
                 out / "run_seconds.json")
    detector = out / "detector"
    detector_ckpt = detector / "checkpoints" / "best.ckpt"
    made_by_prepare(part, detector, marker="results.json")  # seed jobs must not train the common detector at once
    pck = log("heatmap stage (test PCK on the lifters' test subjects)", fit_and_test,
              "heatmap_cpu.yaml", "data/synthetic.yaml", detector, shards,
              "--data.train_sources", json.dumps(split_sources("detector", shards / "detector", "train", weight=1.0,
                                                               augmentation="fisheye", use_3d=True)),
              "--data.val_sources", json.dumps(split_sources("detector", shards / "detector", "val",
                                                             augmentation="none")),
              *extra)["pck"]
    if made_by_prepare(part, shards / "synthetic_stage1"):
        egopose("heatmaps", str(detector_ckpt), str(shards / "synthetic"), "--out", str(shards / "synthetic_stage1"))
    arms: dict[str, dict[int, float]] = {}
    results: dict[str, dict[str, dict]] = {}

    def record(arm: str, seed: int, res: dict) -> None:
        arms.setdefault(arm, {})[seed] = res["mpjpe_mm"]
        results.setdefault(arm, {})[str(seed)] = res

    for seed in part.seeds(seeds):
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
    if not part.whole:
        return None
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
