"""`egopose evaluate CKPT SHARDS... [--out DIR]`: test any stage checkpoint on any shard set, no YAML;
`egopose evaluate CKPT --set NAME=SHARDS ... --out DIR`: on several named sets in one process, into DIR/NAME.

The stage class and its architecture come from the checkpoint (stages.load_stage); the data settings
(input size, and whether batches carry images or pose-only heatmaps) from the stage. A pose-only lifter reads
heatmaps rendered from the 2D labels, or with --lifter-input stored the samples' heatmaps.npy (`egopose
heatmaps`). Every sample of the shards is used once, without augmentation. Writes results.json / results.md /
results.csv (report.write_report) into DIR (default: `<checkpoint folder>/eval_<checkpoint name>`). The
prediction is scored as output against the Neck-relative ground truth; --recenter moves it onto its own Neck.

`--protocol mo2cap2` scores a 3D stage by the Mo2Cap2 protocol instead (protocols.py: the 15 Mo2Cap2 joints taken
from our 16 by name, MPJPE / PA-MPJPE / BA-MPJPE per action and upper / lower), writing predictions.npz,
mo2cap2.json and mo2cap2.md; samples without 3D or with any of the 15 joints unknown are counted and left out.
`--protocol sceneego` is the same on the same 15 joints, per sequence (sceneego.json, sceneego.md).
`--protocol h36m` scores Human3.6M protocols 1 and 2 against the samples' own 17 joints (pose3d_h36m.npy), per
action (h36m.json, h36m.md).
`--protocol unrealego` scores the UnrealEgo protocol (pelvis-relative MPJPE / PA-MPJPE on the 16 joints, per motion
category) against the samples' pelvis3d.npy, e.g. a two-view model on data_recipes/unrealego.py shards
(unrealego.json, unrealego.md).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import numpy as np

from ..data.heatmaps import DEFAULT_SIGMA


def load_reference(path: str | Path):
    """--bone-lengths FILE: a (15, 3) Mo2Cap2 reference pose or 14 bone lengths, metres, as .npy or JSON."""
    path = Path(path)
    try:
        ref = np.load(path, allow_pickle=False) if path.suffix == ".npy" else np.asarray(json.loads(path.read_text()),
                                                                                           np.float64)
        from .protocols import reference_bone_lengths

        reference_bone_lengths(ref)
    except (OSError, ValueError, TypeError) as e:
        raise ValueError(f"{path}: not a reference pose or bone lengths: {e}") from None
    return ref


def predicted_samples(model, urls: list[str], dm, trainer, writer):
    """Predict every sample of `urls` (`writer`: the trainer's PosePredictionWriter); yields (predicted (16, 3)
    pose, the decoded Sample without its image) per sample."""
    from ..data.sample import decode
    from ..data.shards import iter_raw_samples

    trainer.predict(model, datamodule=dm, return_predictions=False)
    with np.load(writer.path) as f:
        predicted = dict(zip(f["keys"].tolist(), f["pose3d"]))
    for url in urls:
        for raw in iter_raw_samples(url):
            sample = decode(raw, url, decode_images=False)
            yield predicted[sample.key], sample


def mo2cap2_protocol(model, checkpoint: Path, urls: list[str], dm, trainer, writer, out_dir: Path,
                     bone_lengths=None, scale: bool = True, protocol: str = "mo2cap2") -> tuple[dict, dict[str, Path]]:
    """Score the Mo2Cap2 (or SceneEgo) protocol on every sample of `urls` against the samples' own 3D
    (Neck-relative), per the samples' `action` (`sequence`); write the report into `out_dir`."""
    from ..skeleton import OURS_OF_MO2CAP2, ROOT_IDX
    from .protocols import PROTOCOL_GROUPS, mo2cap2_errors, to_mo2cap2, write_protocol_report

    pred, target, actions, skipped = [], [], [], {"no 3D": 0, "a Mo2Cap2 joint unknown": 0}
    for predicted, sample in predicted_samples(model, urls, dm, trainer, writer):
        if sample.pose3d is None:
            skipped["no 3D"] += 1
            continue
        if sample.pose3d_mask is not None and not sample.pose3d_mask[OURS_OF_MO2CAP2].all():
            skipped["a Mo2Cap2 joint unknown"] += 1
            continue
        pred.append(predicted)
        target.append(sample.pose3d - sample.pose3d[ROOT_IDX])
        actions.append(sample.meta.get(PROTOCOL_GROUPS[protocol]))
    if not pred:
        raise ValueError(f"no sample in {' '.join(urls)} has the 15 Mo2Cap2 joints' 3D ({skipped})")
    result = mo2cap2_errors(to_mo2cap2(np.stack(pred)), to_mo2cap2(np.stack(target)), actions, bone_lengths, scale,
                            PROTOCOL_GROUPS[protocol])
    result = {**result, "protocol": protocol, "skipped": skipped, "procrustes_scale": scale,
              "bone_lengths": bone_lengths is not None,
              "checkpoint": str(checkpoint), "stage": type(model).__name__}
    paths = write_protocol_report(result, out_dir, f"{type(model).__name__} {checkpoint.name}", protocol)
    return result, {"predictions": writer.path, **paths}


def h36m_protocol(model, checkpoint: Path, urls: list[str], dm, trainer, writer,
                  out_dir: Path) -> tuple[dict, dict[str, Path]]:
    """Score Human3.6M protocols 1 and 2 (protocols.h36m_errors) on every sample of `urls` holding
    pose3d_h36m.npy (the others are counted), per the samples' `action`; write h36m.json / h36m.md."""
    from .protocols import h36m_errors, to_h36m, write_protocol_report

    pred, target, actions, skipped = [], [], [], {"no pose3d_h36m": 0}
    for predicted, sample in predicted_samples(model, urls, dm, trainer, writer):
        if sample.pose3d_h36m is None:
            skipped["no pose3d_h36m"] += 1
            continue
        pred.append(predicted)
        target.append(sample.pose3d_h36m)
        actions.append(str(sample.meta.get("action")))
    if not pred:
        raise ValueError(f"no sample in {' '.join(urls)} holds pose3d_h36m.npy (data_recipes/h36m.py writes it)")
    pred17, known = to_h36m(np.stack(pred))
    result = {**h36m_errors(pred17, np.stack(target), actions, known), "protocol": "h36m", "skipped": skipped,
              "checkpoint": str(checkpoint), "stage": type(model).__name__}
    paths = write_protocol_report(result, out_dir, f"{type(model).__name__} {checkpoint.name}", "h36m")
    return result, {"predictions": writer.path, **paths}


def unrealego_protocol(model, checkpoint: Path, urls: list[str], dm, trainer, writer,
                       out_dir: Path) -> tuple[dict, dict[str, Path]]:
    """Score the UnrealEgo protocol (protocols.unrealego_errors) on every sample of `urls` with all 16 joints' 3D
    and pelvis3d.npy (data_recipes/unrealego.py; the others are counted), per motion category (`action`): both
    poses relative to their pelvis, the predicted pelvis being the midpoint of the predicted hips (our 16 joints
    hold none). The ground truth's pelvis lies off its hips' midpoint (UnrealEgo's mannequin): `pelvis_offset_mm`,
    its mean distance, is an error MPJPE counts and PA-MPJPE (aligned per frame) does not. Writes unrealego.json
    and unrealego.md."""
    from ..skeleton import JOINTS
    from .protocols import unrealego_errors, write_protocol_report

    hips = [JOINTS.index("LeftUpLeg"), JOINTS.index("RightUpLeg")]
    pred, target, actions, offsets = [], [], [], []
    skipped = {"no 3D or no pelvis3d": 0, "a joint unknown": 0}
    for predicted, sample in predicted_samples(model, urls, dm, trainer, writer):
        if sample.pose3d is None or sample.pelvis3d is None:
            skipped["no 3D or no pelvis3d"] += 1
            continue
        if sample.pose3d_mask is not None and not sample.pose3d_mask.all():
            skipped["a joint unknown"] += 1
            continue
        pred.append(predicted - predicted[hips].mean(0))
        target.append(sample.pose3d - sample.pelvis3d)
        offsets.append(float(np.linalg.norm(sample.pelvis3d - sample.pose3d[hips].mean(0))))
        actions.append(str(sample.meta.get("action")))
    if not pred:
        raise ValueError(f"no sample in {' '.join(urls)} holds all 16 joints' 3D and pelvis3d.npy "
                         f"(data_recipes/unrealego.py writes them; {skipped})")
    result = {**unrealego_errors(np.stack(pred), np.stack(target), actions), "protocol": "unrealego",
              "pelvis_offset_mm": 1000.0 * float(np.mean(offsets)), "skipped": skipped,
              "checkpoint": str(checkpoint), "stage": type(model).__name__}
    paths = write_protocol_report(result, out_dir, f"{type(model).__name__} {checkpoint.name}", "unrealego")
    return result, {"predictions": writer.path, **paths}


# --protocol NAME -> its scoring function (model, checkpoint, urls, dm, trainer, writer, out_dir, **options) ->
# (result, paths); those in ALIGNED_PROTOCOLS also take bone_lengths and scale. xr_egopose is the stage's own test.
PROTOCOLS = {"mo2cap2": functools.partial(mo2cap2_protocol, protocol="mo2cap2"),
             "sceneego": functools.partial(mo2cap2_protocol, protocol="sceneego"),
             "h36m": h36m_protocol, "unrealego": unrealego_protocol}
ALIGNED_PROTOCOLS = ("mo2cap2", "sceneego")


def evaluate(checkpoint: str | Path, shards: list[str], out_dir: str | Path | None = None, batch_size: int = 16,
             num_workers: int = 0, sigma: float = DEFAULT_SIGMA, official_counting: bool = False,
             accelerator: str = "auto", limit_batches: int | None = None,
             lifter_input: str = "rendered", recenter: bool = False, protocol: str = "xr_egopose",
             bone_lengths=None, procrustes_scale: bool = True) -> tuple[dict, dict[str, Path]]:
    """Test the stage saved in `checkpoint` on `shards`; returns (normalised results, written paths).
    `recenter`: score each predicted pose moved onto its own Neck (default: as predicted, the Neck's error kept).
    `protocol="mo2cap2"` / `"sceneego"`: `mo2cap2_protocol` with `bone_lengths` (a reference pose or lengths;
    None: no BA-MPJPE) and `procrustes_scale`; `"h36m"`: `h36m_protocol`; `"unrealego"`: `unrealego_protocol`;
    each returns its result dict.

    Raises FileNotFoundError (a missing checkpoint or shard) and InputError (a bad checkpoint, shards holding no
    sample, a bad sample: SampleError); nothing is written then.
    """
    import lightning.pytorch as pl

    from ..data.datamodule import EgoPoseDataModule, SourceConfig
    from ..data.shards import expand_paths
    from ..inference.writer import PosePredictionWriter
    from ..stages import load_stage
    from .metrics import PoseMetrics
    from .report import normalize_results, write_report

    checkpoint = Path(checkpoint)
    model = load_stage(checkpoint)
    urls = expand_paths(shards)
    if not urls:
        raise FileNotFoundError(f"no shards in {shards}")
    if official_counting or recenter:
        if not hasattr(model, "test_pose_metrics"):
            raise ValueError(f"{checkpoint}: {type(model).__name__} has no 3D metrics; "
                             f"{'--official-counting' if official_counting else '--recenter'} does not apply")
        model.test_pose_metrics = PoseMetrics(pa=True, double_count_unmapped=official_counting, recenter=recenter)
    source = SourceConfig(name="eval", shards=urls, augmentation="none", lifter_input=lifter_input)
    dm = EgoPoseDataModule(test_sources=[source], batch_size=batch_size, num_workers=num_workers,
                           image_size=model.image_size, sigma=sigma, pose_only=not model.reads_images)
    out_dir = Path(out_dir) if out_dir else checkpoint.parent / f"eval_{checkpoint.stem}"
    writer = PosePredictionWriter(str(out_dir))
    if protocol != "xr_egopose" and not hasattr(model, "test_pose_metrics"):
        raise ValueError(f"{checkpoint}: {type(model).__name__} predicts no 3D; --protocol {protocol} does not apply")
    trainer = pl.Trainer(accelerator=accelerator, devices=1, logger=False, enable_checkpointing=False,
                         callbacks=[writer] if protocol != "xr_egopose" else [],
                         enable_model_summary=False, enable_progress_bar=sys.stderr.isatty(),
                         default_root_dir=out_dir, limit_test_batches=limit_batches,
                         limit_predict_batches=limit_batches)
    if protocol in PROTOCOLS:
        options = dict(bone_lengths=bone_lengths, scale=procrustes_scale) if protocol in ALIGNED_PROTOCOLS else {}
        return PROTOCOLS[protocol](model, checkpoint, urls, dm, trainer, writer, out_dir, **options)
    logged = trainer.test(model, datamodule=dm, verbose=False)
    losses = {k.replace("/", "_"): float(v) for k, v in (logged[0] if logged else {}).items()
              if "loss" in k or "mse" in k}
    stage = type(model).__name__
    results = {**model.last_test_results, **losses, "stage": stage, "checkpoint": str(checkpoint),
               "shards": " ".join(shards), "official_counting": bool(official_counting)}
    if hasattr(model, "test_pose_metrics"):
        results["recentered"] = bool(recenter)
    paths = write_report(results, out_dir, title=f"{stage} {checkpoint.name}")
    return normalize_results(results), paths


def main(argv: list[str]) -> int:
    """egopose evaluate ARGV: parse, score the shards or each --set NAME=SHARDS (into OUT/NAME), print per set its
    scores and results files; exit status 0, or 2 with one line on stderr."""
    parser = argparse.ArgumentParser(prog="egopose evaluate", description=(
        "Test any stage checkpoint (class read from the checkpoint) on any shard set, no YAML needed; writes "
        "results.json, results.md (the paper's Table 2 layout) and results.csv."))
    parser.add_argument("checkpoint", help="a HeatmapStage, LiftingStage or EndToEnd checkpoint (.ckpt)")
    parser.add_argument("shards", nargs="*", help="shard files, directories, brace patterns or globs, or webdataset "
                                                  "URLs (pipe:CMD, http(s)://...; brace patterns only)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=SHARDS", dest="sets",
                        help="instead of SHARDS: a named test set (SHARDS space-separated), repeatable; each is "
                             "scored on its own into OUT/NAME")
    parser.add_argument("--out", help="output folder (default: <checkpoint folder>/eval_<checkpoint name>)")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--num-workers", type=int, default=0, help="DataLoader workers")
    parser.add_argument("--sigma", type=float, default=DEFAULT_SIGMA,
                        help="heatmap Gaussian sigma in heatmap px (targets and pose-only input heatmaps)")
    parser.add_argument("--official-counting", action="store_true",
                        help="count like the released evaluator (frames with no action category twice in All)")
    parser.add_argument("--accelerator", default="auto", help="cpu, gpu or auto")
    parser.add_argument("--limit-batches", type=int, default=None, help="test on the first N batches only")
    parser.add_argument("--lifter-input", choices=("rendered", "stored"), default="rendered",
                        help="pose-only lifter input: heatmaps rendered from the 2D labels, or the stored heatmaps.npy")
    parser.add_argument("--recenter", action="store_true",
                        help="move each predicted pose onto its own Neck before scoring (Neck error 0); default: the "
                             "prediction as output against the Neck-relative ground truth, as the paper's table")
    parser.add_argument("--protocol", choices=("xr_egopose", *PROTOCOLS),
                        default="xr_egopose",
                        help="mo2cap2: the 15 Mo2Cap2 joints by name, MPJPE / PA-MPJPE / BA-MPJPE per action, upper "
                             "0-6 / lower 7-14 (mo2cap2.json, mo2cap2.md); sceneego: the same per sequence "
                             "(sceneego.json, sceneego.md); h36m: Human3.6M protocol 1 (pelvis-relative MPJPE) and 2 "
                             "(PA-MPJPE) on its 17 joints (those the model predicts), per action (h36m.json, h36m.md); "
                             "unrealego: pelvis-relative MPJPE / PA-MPJPE on the 16 joints per motion category, the "
                             "predicted pelvis the midpoint of the predicted hips (unrealego.json, unrealego.md)")
    parser.add_argument("--bone-lengths", help="mo2cap2 / sceneego: reference for BA-MPJPE, a (15, 3) Mo2Cap2 pose "
                                               "or 14 bone lengths in metres (.npy or JSON); without it no BA-MPJPE")
    parser.add_argument("--no-procrustes-scale", action="store_true",
                        help="mo2cap2 / sceneego: rigid Procrustes (rotation + translation); default: with scale, "
                             "as the authors' Python code")
    args = parser.parse_args(argv)
    if bool(args.shards) == bool(args.sets):
        parser.error("give either SHARDS or one or more --set NAME=SHARDS")
    if args.sets and not args.out:
        parser.error("--set needs --out (each set is written to OUT/NAME)")
    sets = {None: args.shards}
    if args.sets:
        bad = [s for s in args.sets if "=" not in s or not s.split("=", 1)[0] or not s.split("=", 1)[1].split()]
        if bad:
            parser.error(f"--set takes NAME=SHARDS, got {bad[0]!r}")
        sets = {s.split("=", 1)[0]: s.split("=", 1)[1].split() for s in args.sets}

    from ..data.sample import SampleError

    for name, shards in sets.items():
        try:
            if args.protocol not in ALIGNED_PROTOCOLS and (args.bone_lengths or args.no_procrustes_scale):
                raise ValueError("--bone-lengths and --no-procrustes-scale belong to --protocol mo2cap2 or sceneego")
            reference = load_reference(args.bone_lengths) if args.bone_lengths else None
            out = Path(args.out) / name if name else args.out
            results, paths = evaluate(args.checkpoint, shards, out, args.batch_size, args.num_workers,
                                      args.sigma, args.official_counting, args.accelerator, args.limit_batches,
                                      args.lifter_input, args.recenter, args.protocol, reference,
                                      not args.no_procrustes_scale)
        except (FileNotFoundError, ValueError, SampleError) as e:  # SampleError is a ValueError: named shard/key
            print(f"egopose evaluate: {name + ': ' if name else ''}{e}", file=sys.stderr)
            return 2
        parts = [f"{results['samples']} samples"]
        for key, unit, scale in (("mpjpe_mm", "mm", 1), ("upper_mm", "mm", 1), ("lower_mm", "mm", 1),
                                 ("pa_mpjpe_mm", "mm", 1), ("ba_mpjpe_mm", "mm", 1), ("pck", "%", 100)):
            if results.get(key) is not None:
                parts.append(f"{key.removesuffix('_mm')} {scale * results[key]:.1f} {unit}")
        print(f"{name + ': ' if name else ''}" + ", ".join(parts))
        print(f"results: {', '.join(str(p) for p in paths.values())}")
    return 0
