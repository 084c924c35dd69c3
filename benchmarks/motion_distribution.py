"""How far the procedural motion families are from a real motion corpus, per family and per joint.

    .venv/bin/python benchmarks/motion_distribution.py --corpus ../shared/data/mocap/bandai1 [--units cm]
        [--subjects 12] [--frames 150] [--seed 0]

Both sides become the same features: joint angles (degrees; elbow / knee flexion, shoulder / hip elevation
from the trunk axis, ankle, trunk lean from vertical, head from the trunk axis) and body-frame poses
(Neck-relative, turned so the hips face +z, scaled to a 1.45 m head-to-ankle length, mm). A distance is the
1-D Wasserstein-1 distance between the two marginal distributions (from 100 quantiles), averaged over the
angles (deg) or over the joints' x, y, z (mm). Each family is compared with the corpus clips of its action
(MATCH; Bandai-Namco content names) where the corpus has them and with the whole corpus; each mix (the
generator's default families, the wide set) with the whole corpus. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from egopose_pl.data.synthetic.body import FAMILIES, WIDE_FAMILIES, procedural_motion, random_body
from egopose_pl.data.synthetic.library import expand_motion, load_clip
from egopose_pl.data.synthetic.motion_io import UNITS, MotionError, stature
from egopose_pl.evaluation.report import markdown_table
from egopose_pl.skeleton import JOINTS

J = {n: i for i, n in enumerate(JOINTS)}
REFERENCE_STATURE_M = 1.45
QUANTILES = np.linspace(0.005, 0.995, 100)
# family -> the corpus actions it imitates (Bandai-Namco Research Motiondataset-1 contents)
MATCH: dict[str, tuple[str, ...]] = {
    "walking": ("walk",), "running": ("run", "dash"), "kicking": ("kick",), "boxing": ("punch",),
    "waving": ("bye", "byebye"), "greeting": ("bow",), "dancing": ("dance-short",),
}


def _angle(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3) x2 -> (...) angle between the vectors, degrees."""
    cos = (u * v).sum(-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1) + 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def joint_angles(joints: np.ndarray) -> dict[str, np.ndarray]:
    """(T, 16, 3) world joints (Y up) -> {angle name: (T,) degrees}, from positions only."""
    j = joints
    hips = 0.5 * (j[:, J["LeftUpLeg"]] + j[:, J["RightUpLeg"]])
    down = hips - j[:, J["Neck"]]
    out = {"trunk_lean": _angle(-down, np.array([0.0, 1.0, 0.0])),
           "head": _angle(j[:, J["Head"]] - j[:, J["Neck"]], -down)}
    for side in ("Left", "Right"):
        s = side[0]
        arm, fore, hand = (j[:, J[side + n]] for n in ("Arm", "ForeArm", "Hand"))
        hip, knee, ankle, toe = (j[:, J[side + n]] for n in ("UpLeg", "Leg", "Foot", "ToeBase"))
        out[f"shoulder_{s}"] = _angle(fore - arm, down)
        out[f"elbow_{s}"] = 180 - _angle(arm - fore, hand - fore)
        out[f"hip_{s}"] = _angle(knee - hip, down)
        out[f"knee_{s}"] = 180 - _angle(hip - knee, ankle - knee)
        out[f"ankle_{s}"] = _angle(ankle - knee, toe - ankle)
    return out


def body_frame_pose(joints: np.ndarray) -> np.ndarray:
    """(T, 16, 3) world joints -> (T, 16, 3) mm: Neck-relative, turned about Y so the hip line is +x (the body
    faces +z), scaled to a REFERENCE_STATURE_M head-to-ankle length."""
    rel = joints - joints[:, J["Neck"]][:, None]
    left = joints[:, J["LeftUpLeg"]] - joints[:, J["RightUpLeg"]]
    yaw = np.arctan2(left[:, 2], left[:, 0])  # rotate by -yaw about Y: left -> +x
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x, z = rel[..., 0], rel[..., 2]
    turned = np.stack([c * x + s * z, rel[..., 1], -s * x + c * z], -1)
    return turned * (REFERENCE_STATURE_M / stature(joints)) * 1000.0


def features(clips: list[np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Clips (T_i, 16, 3) -> ({angle: (sum T,) deg}, (sum T, 16, 3) body-frame pose mm)."""
    angles = [joint_angles(c) for c in clips]
    return ({k: np.concatenate([a[k] for a in angles]) for k in angles[0]},
            np.concatenate([body_frame_pose(c) for c in clips]))


def w1(a: np.ndarray, b: np.ndarray) -> float:
    """1-D Wasserstein-1 distance between two samples (from QUANTILES)."""
    return float(np.abs(np.quantile(a, QUANTILES) - np.quantile(b, QUANTILES)).mean())


def distances(synthetic, real) -> dict:
    """Per angle (deg) and per joint (mm, mean over x, y, z; Neck is the origin and left out) W1 distances and
    their means."""
    (sa, sp), (ra, rp) = synthetic, real
    angle = {k: round(w1(sa[k], ra[k]), 1) for k in sa}
    joint = {n: round(float(np.mean([w1(sp[:, i, d], rp[:, i, d]) for d in range(3)])), 1)
             for i, n in enumerate(JOINTS) if n != "Neck"}
    return {"angle_deg": round(float(np.mean(list(angle.values()))), 1),
            "pose_mm": round(float(np.mean(list(joint.values()))), 1), "per_angle": angle, "per_joint": joint}


def family_clips(family: str, subjects: int, frames: int, seed: int) -> list[np.ndarray]:
    """`subjects` random bodies doing `family` for `frames` frames each (30 fps)."""
    out = []
    for k in range(subjects):
        rng = np.random.default_rng([seed, k, sorted(WIDE_FAMILIES).index(family)])
        out.append(procedural_motion(random_body(rng), family, frames, rng).joints)
    return out


def corpus_clips(paths: list[str], units: str | None) -> tuple[dict[str | None, list[np.ndarray]], dict]:
    """Every usable clip of the corpus by action; skipped files with their reasons."""
    by_action: dict[str | None, list[np.ndarray]] = {}
    skipped = {}
    for path, _direct in expand_motion(paths):
        try:
            m = load_clip(path, units)
        except MotionError as e:
            skipped[path] = str(e)
            continue
        by_action.setdefault(m.action, []).append(m.joints)
    return by_action, skipped


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default = [str(Path(os.environ["EGOPOSE_MOCAP"]) / "bandai1")] if os.environ.get("EGOPOSE_MOCAP") else None
    parser.add_argument("--corpus", nargs="+", default=default, required=default is None,
                        help="BVH / NPZ files, directories or globs of real motion")
    parser.add_argument("--units", choices=sorted(UNITS), default=None, help="BVH units (default: detected)")
    parser.add_argument("--subjects", type=int, default=12, help="random bodies per family")
    parser.add_argument("--frames", type=int, default=150, help="frames per body and family (30 fps)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    by_action, skipped = corpus_clips(args.corpus, args.units)
    if not by_action:
        print(f"no usable clip in {args.corpus}", file=sys.stderr)
        return 2
    real_all = features([c for clips in by_action.values() for c in clips])
    synth = {f: family_clips(f, args.subjects, args.frames, args.seed) for f in WIDE_FAMILIES}
    families = {}
    for family, clips in synth.items():
        mine = features(clips)
        real = [c for a in MATCH.get(family, ()) for c in by_action.get(a, [])]
        families[family] = {"actions": list(MATCH.get(family, ())) if real else [],
                            "real_frames": int(sum(len(c) for c in real)),
                            "matched": distances(mine, features(real)) if real else None,
                            "corpus": distances(mine, real_all)}
    mixes = {name: distances(features([c for f in group for c in synth[f]]), real_all)
             for name, group in (("default", FAMILIES), ("wide", WIDE_FAMILIES))}
    print(f"corpus: {', '.join(args.corpus)}: {sum(len(v) for v in by_action.values())} clips, "
          f"{len(real_all[1])} frames, {len(skipped)} skipped; synthetic: {args.subjects} bodies x {args.frames} "
          f"frames per family\n")
    print(markdown_table(["family", "corpus actions", "real frames", "angles W1 (deg)", "pose W1 (mm)",
                  "angles W1, whole corpus", "pose W1, whole corpus"],
                 [[f, "+".join(d["actions"]) or "-", d["real_frames"],
                   *((d["matched"]["angle_deg"], d["matched"]["pose_mm"]) if d["matched"] else ("-", "-")),
                   d["corpus"]["angle_deg"], d["corpus"]["pose_mm"]] for f, d in families.items()]))
    print("\nAll families mixed vs the whole corpus:\n")
    print(markdown_table(["mix", "angles W1 (deg)", "pose W1 (mm)"],
                 [[name, d["angle_deg"], d["pose_mm"]] for name, d in mixes.items()]))
    print("\nPer joint, pose W1 (mm), mix vs the whole corpus:\n")
    print(markdown_table(["joint", *mixes], [[n, *(d["per_joint"][n] for d in mixes.values())]
                                     for n in mixes["default"]["per_joint"]]))
    print("\nPer angle, W1 (deg), mix vs the whole corpus:\n")
    print(markdown_table(["angle", *mixes], [[n, *(d["per_angle"][n] for d in mixes.values())]
                                     for n in mixes["default"]["per_angle"]]))
    print(json.dumps({"corpus": args.corpus, "skipped": len(skipped), "families": families, "mixes": mixes}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
