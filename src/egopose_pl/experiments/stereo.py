"""`egopose experiment stereo`: a lifter on one fisheye against the glasses' two (results/stereo.md)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from ..configs import conf_path
from ..evaluation.report import markdown_table
from ..models.losses import LossWeights
from ..recipes.synthetic import generate
from ..skeleton import JOINTS
from .runner import WHOLE, Part, RunLog, fit_and_test, made_by_prepare, no_progress_bar, same_size, split_sources
from .stats import VERDICT_RULE, bar_figure, fmt_mean_std, fmt_per_seed, paired

HELP = "a lifter on one fisheye (left or right) vs on both views of the glasses"
OPTIONS = {
    "subjects": (int, "pose-only stereo subjects"),
    "frames": (int, "frames per subject"),
    "epochs": (int, "training epochs (x 100 batches) per model"),
}
QUICK = dict(seeds=2, subjects=3, frames=16, epochs=1)
QUICK_ARGS = True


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


def run(out: Path, seeds: int = 3, subjects: int = 20, frames: int = 1000, epochs: int = 4, workers: int = 2,
           quiet: bool = True, extra: Sequence[str] = (), command: str | None = None,
           part: Part = WHOLE) -> Path | None:
    """One fisheye against the glasses' two (the synthetic stereo rig, pose-only): on the same generated stereo
    subjects (`--rig stereo --pose-only`), the dual-branch lifter (conf/lifting_cpu.yaml) reading one view as a
    mono sample (left, or right: its 2D, the 3D in its camera frame) against the two-view lifter
    (conf/lifting_stereo_cpu.yaml: both views' maps stacked, the 3D in the device frame). Controls for the
    reconstruction term (the two-view one sums twice the cells): both the two-view and the left-view lifter with
    lambda_hm halved, a 2 x 2 of views and weight. Neck-relative MPJPE is the same in any rigid frame the
    prediction and the truth share, so the frames compare. Same frames, steps (`epochs` x 100 of batch 32),
    corruption and augmentation profile for every arm; seeds 0..seeds-1 vary initialisation and data order.
    Tested on the held-apart test subjects, per body part (BODY_PARTS). Writes report.md, results.json (every arm,
    every seed) and figures/ under `out`; rerunning skips finished runs. `part`: the data alone, one seed's runs (no
    report: runner.Part), or all of it."""
    start = time.time()
    same_size(out, dict(experiment="stereo", subjects=subjects, frames=frames, epochs=epochs, extra=list(extra)),
              part, seeds)
    shards = out / "data"
    if made_by_prepare(part, shards / "synthetic_stereo_pose"):
        print(f"[stereo] generating synthetic data under {shards}", flush=True)
        generate(shards / "synthetic_stereo_pose", subjects, frames, seed=40, pose_only=True, workers=workers,
                 rig="stereo")
    extra = [*no_progress_bar(quiet), "--trainer.max_epochs", str(epochs), *extra]
    root = shards / "synthetic_stereo_pose"
    log = RunLog("stereo", len(part.seeds(seeds)) * len(STEREO_ARMS), out / "run_seconds.json")
    mpjpe: dict[str, dict[int, float]] = {}
    results: dict[str, dict[str, dict]] = {}
    for seed in part.seeds(seeds):
        for arm, (folder, view, lambda_hm) in STEREO_ARMS.items():
            runs = out / f"seed{seed}" / folder
            if view is None:  # the two-view config layered over the mono one, its default_root_dir set back
                args = ["--config", conf_path("lifting_stereo_cpu.yaml"), "--trainer.default_root_dir", str(runs)]
            else:  # the data config's sources, each reading that one view
                args = []
                for split in ("train", "val", "test"):
                    kind = {"augmentation": "fisheye", "use_3d": True} if split == "train" else {"augmentation": "none"}
                    args += [f"--data.{split}_sources",
                             json.dumps(split_sources("synthetic_stereo_pose", root, split, view=view, **kind))]
            res = log(f"seed {seed} {arm}", fit_and_test, "lifting_cpu.yaml", "data/synthetic_stereo_pose.yaml",
                      runs, shards, *args, "--model.init_args.loss.lambda_hm", str(lambda_hm),
                      "--seed_everything", str(seed), "--data.seed", str(seed), *extra)
            mpjpe.setdefault(arm, {})[seed] = res["mpjpe_mm"]
            results.setdefault(arm, {})[str(seed)] = res
    if not part.whole:
        return None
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
