"""`egopose experiment motion`: what real motion buys a lifter (results/motion.md). The mocap folder (bandai1/,
cmu/) comes from --mocap or the EGOPOSE_MOCAP environment variable."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputError
from ..evaluation.report import markdown_table, normalize_results
from ..recipes.synthetic import generate
from .runner import WHOLE, Part, RunLog, egopose, job_args, made_by_prepare, no_progress_bar, same_size
from .stats import VERDICT_RULE, fmt_mean_std, fmt_per_seed, mean_std, paired

HELP = "procedural vs real (Bandai-Namco) motion vs both vs the wide families, tested on CMU clips too"
OPTIONS = {
    "subjects": (int, "pose-only subjects per dataset"),
    "frames": (int, "frames per subject"),
    "epochs": (int, "training epochs (x batches) per model"),
    "batches": (int, "training batches per epoch"),
    "mocap": (str, "folder holding bandai1/ and cmu/ (e.g. shared/data/mocap); else $EGOPOSE_MOCAP"),
}
QUICK = {"subjects": 3, "frames": 12, "epochs": 1, "batches": 2, "batch_size": 4, "image_size": 64}
QUICK_ARGS = False  # its own sizes (QUICK)


MOTION_ARMS = {  # arm -> training datasets (equal weights)
    "procedural": ("procedural",), "bandai": ("bandai",), "procedural + bandai": ("procedural", "bandai"),
    "wide procedural": ("wide",),
}
MOTION_TESTS = {  # test set -> (dataset, shard pattern)
    "procedural subjects": ("procedural", "test-*.tar"), "Bandai-Namco clips": ("bandai", "test-*.tar"),
    "CMU clips": ("cmu", "*.tar"),
}
# the generated pose-only sets the runs read (_motion_data makes them)
MOTION_DATA = sorted({d for sets in MOTION_ARMS.values() for d in sets} | {d for d, _ in MOTION_TESTS.values()})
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


def run(out: Path, subjects: int = 40, frames: int = 160, epochs: int = 2, batches: int = 100, seeds: int = 3,
           batch_size: int = 32, image_size: int = 256, workers: int = 2, mocap: str | None = None,
           quiet: bool = True, extra: Sequence[str] = (), command: str | None = None,
           part: Part = WHOLE) -> Path | None:
    """The lifter (lifting_cpu.yaml, pose-only) trained on each MOTION_ARMS arm with `seeds` seeds and the same
    budget (epochs x batches x batch_size), each tested on every MOTION_TESTS set (`egopose evaluate --set`).
    Seeds vary initialisation and data order. Resumable: a run whose three results exist is kept. Writes
    report.md (headed by `command`), results.json and figures/motion.png into `out`; returns the report's path.
    `mocap`: the folder of bandai1/ and cmu/, else $EGOPOSE_MOCAP; `extra`: appended to every `egopose fit`;
    `part`: the data alone, one seed's runs (no report: runner.Part), or all of it."""
    start = time.time()
    mocap = mocap or os.environ.get("EGOPOSE_MOCAP")
    if not mocap:
        raise InputError("no motion corpus: pass --mocap DIR (a folder holding bandai1/ and cmu/, e.g. "
                         "../shared/data/mocap beside a checkout) or set EGOPOSE_MOCAP")
    mocap = Path(mocap).resolve()
    same_size(out, dict(experiment="motion", subjects=subjects, frames=frames, epochs=epochs, batches=batches,
                        batch_size=batch_size, image_size=image_size, mocap=str(mocap)), part, seeds)
    shards = out / "data"
    made = made_by_prepare(part, *(shards / name for name in MOTION_DATA))
    data = _motion_data(shards, Path(mocap), subjects, frames, workers) if made else {}
    common = ["--trainer.max_epochs", str(epochs), "--data.batches_per_epoch", str(batches),
              "--data.batch_size", str(batch_size), "--data.image_size", str(image_size), "--data.num_workers", "1",
              *no_progress_bar(quiet), *extra]
    runs = [(arm, seed) for seed in part.seeds(seeds) for arm in MOTION_ARMS]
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
                egopose("fit", *job_args("lifting_cpu.yaml", "data/synthetic_pose.yaml", root, shards),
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
    if not part.whole:
        return None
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
