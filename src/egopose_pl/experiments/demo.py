"""`egopose demo` (`make demo`): the paper's chain on generated data, every step a real `egopose` command run
through the CLI's entry point, exactly as a user runs it (results/demo.md)."""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import Sequence

from ..evaluation.report import format_table2, normalize_results
from .runner import cached, egopose, fit_and_test, generate_sets, no_progress_bar, test_only


def demo(out: Path, subjects: int = 10, frames: int = 100, pose_subjects: int = 20, pose_frames: int = 1000,
         lifting_epochs: int = 4, heatmap_epochs: int = 8, finetune_epochs: int = 2, e2e_epochs: int = 4,
         workers: int = 2, quiet: bool = False, extra: Sequence[str] = (), seed: int = 0) -> dict[str, Path]:
    """The paper's chain on synthetic data: the lifter pre-trained pose-only -> the heatmap stage -> its
    heatmaps written over the rendered frames (`egopose heatmaps`) -> the lifter fine-tuned on them -> end to
    end. The lifter is fine-tuned on the stage-1 maps of a second rendered set of `subjects` (synthetic_heldout)
    that stage 1 never trained on, so its training maps are as good as a test frame's; end to end trains on both
    rendered sets (conf/data/synthetic_heldout.yaml) and keeps its best validation checkpoint. Four 3D figures on the
    same rendered test frames (the lifter on label heatmaps, on stage-1 heatmaps before and after fine-tuning,
    end to end) and PCK before / after end-to-end training. `seed`: the data's subjects (every set) and every
    run's initialisation and order (--seed_everything, --data.seed). Returns the paths of the report and the
    checkpoints. `extra`: CLI arguments appended to every `egopose fit` / `test`. Rerunning into the same `out`
    skips the steps that finished (their results.json; delete `out` to start over)."""
    start = time.time()
    shards = generate_sets("demo", out / "data", workers, synthetic=(subjects, frames, 3 * seed),
                           synthetic_pose=(pose_subjects, pose_frames, 3 * seed + 1),
                           synthetic_heldout=(subjects, frames, 3 * seed + 2))
    extra = [*no_progress_bar(quiet), "--seed_everything", str(seed), "--data.seed", str(seed), *extra]
    lifting_ckpt = out / "lifting" / "checkpoints" / "best.ckpt"
    heatmap_ckpt = out / "heatmap" / "checkpoints" / "best.ckpt"
    finetuned_ckpt = out / "lifting_finetuned" / "checkpoints" / "best.ckpt"
    cached(out / "lifting", fit_and_test, "lifting_cpu.yaml", "data/synthetic_pose.yaml", out / "lifting", shards,
           "--trainer.max_epochs", str(lifting_epochs), *extra)
    heatmap = cached(out / "heatmap", fit_and_test, "heatmap_cpu.yaml", "data/synthetic.yaml", out / "heatmap",
                     shards, "--trainer.max_epochs", str(heatmap_epochs), *extra)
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
    e2e = cached(out / "end_to_end", fit_and_test, "end_to_end_cpu.yaml", "data/synthetic_heldout.yaml",
                 out / "end_to_end",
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


def demo_parser() -> argparse.ArgumentParser:
    """`egopose demo`'s options, each with its default (the sizes of results/demo.md)."""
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
    parser.add_argument("--e2e-epochs", type=int, default=4, help="end-to-end epochs (x 25 steps, each validated)")
    parser.add_argument("--workers", type=int, default=2, help="processes generating the synthetic data")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--seed", type=int, default=0,
                        help="the generated subjects (every set) and every run's --seed_everything / --data.seed")
    return parser


def demo_main(argv: list[str]) -> int:
    """`egopose demo ARGV [-- FIT/TEST ARGS]`: run the chain, print its MPJPE and PCK lines and the paths; exit 0."""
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
