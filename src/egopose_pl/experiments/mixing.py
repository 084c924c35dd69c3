"""`egopose experiment mixing`: 2D-only samples through the images (results/mixing.md)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Sequence

from ..evaluation.report import markdown_table
from .runner import WHOLE, Part, RunLog, fit_and_test, generate_sets, no_progress_bar, same_size, split_sources
from .stats import VERDICT_RULE, bar_figure, fmt_mean_std, fmt_per_seed, paired

HELP = "3D alone vs 3D + 2D-only samples through the images, with a steps control"
OPTIONS = {
    "subjects": (int, "rendered subjects with 3D (about 70 percent of them train)"),
    "subjects_2d": (int, "rendered subjects whose training split gives the 2D-only samples"),
    "frames": (int, "frames per rendered subject"),
    "pose_subjects": (int, "pose-only lifter subjects"),
    "pose_frames": (int, "frames per pose-only subject"),
    "heatmap_epochs": (int, "heatmap-stage epochs (x 50 steps) of the base arm, doubled in the others"),
    "e2e_epochs": (int, "end-to-end epochs (x 25 steps) of the base arm, doubled in the others"),
    "image_size": (int, "model input side (px) of every run"),
}
QUICK = dict(seeds=2, subjects=3, subjects_2d=3, frames=4, pose_subjects=3, pose_frames=16, heatmap_epochs=1,
             e2e_epochs=1)
QUICK_ARGS = True


MIXING_ARMS = {
    "3D half": ("3d_half", 1),
    "3D half + 2D-only half": ("mixed", 2),
    "3D half, the mixed arm's steps": ("3d_half_long", 2),
}  # arm -> (run folder, step multiple of the base budget)


def run(out: Path, seeds: int = 5, subjects: int = 10, subjects_2d: int = 8, frames: int = 100,
           pose_subjects: int = 20, pose_frames: int = 1000, heatmap_epochs: int = 2, e2e_epochs: int = 2,
           image_size: int = 160, workers: int = 2, quiet: bool = True, extra: Sequence[str] = (),
           command: str | None = None, part: Part = WHOLE) -> Path | None:
    """2D-only samples through the images, the paper's egocentric protocol on synthetic data. The training
    subjects with 3D (`subjects` rendered, ~70% of them train) and as many other rendered training subjects
    with their 2D labels only (`subjects_2d`, their train split; use_3d false, so lambda_p is 0 for them).
    Per seed: a pose-only dual lifter (conf/lifting_cpu.yaml), then per arm a heatmap stage
    (conf/heatmap_cpu.yaml) and end to end (conf/end_to_end_cpu.yaml) from it and the lifter:
    - "3D half": both stages on the 3D subjects alone (`heatmap_epochs` x 50 and `e2e_epochs` x 25 steps);
    - "3D half + 2D-only half": both stages on both halves at weight 0.5 each and twice the steps, so the 3D
      samples seen (and the 3D half's images) equal the first arm's in expectation;
    - "3D half, the mixed arm's steps": the 3D subjects alone with the doubled steps, the control that
      separates more steps from more 2D labels.
    Every run at `image_size` px (the CPU configs' 256 costs ~2.5x the time). Tested on the 3D subjects' test
    split: end-to-end MPJPE, the heatmap stage's and the end-to-end PCK.
    Writes report.md, results.json (every arm, every seed) and figures/; rerunning skips finished runs. `part`:
    the data alone, one seed's runs (no report: runner.Part), or all of it."""
    start = time.time()
    same_size(out, dict(experiment="mixing", subjects=subjects, subjects_2d=subjects_2d, frames=frames,
                        pose_subjects=pose_subjects, pose_frames=pose_frames, heatmap_epochs=heatmap_epochs,
                        e2e_epochs=e2e_epochs, image_size=image_size, extra=list(extra)), part, seeds)
    shards = generate_sets("mixing", out / "data", workers, part, synthetic=(subjects, frames, 30),
                       only_2d=(subjects_2d, frames, 31), synthetic_pose=(pose_subjects, pose_frames, 32))
    extra = ["--data.image_size", str(image_size), *no_progress_bar(quiet), *extra]
    with_3d = split_sources("synthetic", shards / "synthetic", "train", augmentation="fisheye", use_3d=True)
    only_2d = split_sources("only_2d", shards / "only_2d", "train", augmentation="fisheye", use_3d=False)
    train = {"3d_half": with_3d, "3d_half_long": with_3d,
             "mixed": [dict(with_3d[0], weight=0.5), dict(only_2d[0], weight=0.5)]}
    log = RunLog("mixing", len(part.seeds(seeds)) * (1 + 2 * len(MIXING_ARMS)), out / "run_seconds.json")
    mpjpe: dict[str, dict[int, float]] = {}
    pck: dict[str, dict[int, float]] = {}
    results: dict[str, dict[str, dict]] = {}
    for seed in part.seeds(seeds):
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
    if not part.whole:
        return None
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
