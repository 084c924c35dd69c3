"""UnrealEgo (ECCV 2022) and UnrealEgo2 (CVPR 2024) recipe: the released stereo sequences -> multi-view shards.

`python data_recipes/unrealego.py --root UnrealEgoData --calibration fisheye_calibration_UEP.json --out DIR`

Layout: ROOT/<Env>/<Day|Night>/<HumanModel>/<Glasses>/<category 001-030>/<motion>/ with
`fisheye_final_image/camera_{left,right}/final_<i>.png` (1024x1024) and `json/frame_<i>.json`; the split files
ROOT/train.txt, validation.txt, test.txt list one sequence folder per line, as the authors' local paths: the last
six path components name it under ROOT. UnrealEgo2 is released as separate image and pose folders
(`UnrealEgoData2_*_rgb`, `*_pose`): --pose-root (default --root) holds the `json/` folders.
- per-frame json: `joints` {name: {`camera_left_pts3d`, `camera_right_pts3d` (cm, each camera's OpenCV frame),
  `camera_left_pts2d`, `camera_right_pts2d` (px), `device_pts3d` (cm, UnrealEgo2 only), ...}}: the 16 evaluation
  joints (skeleton.UNREALEGO_JOINTS) mapped by name onto ours, the pelvis kept as pelvis3d.npy for the
  pelvis-relative protocol, cm -> m;
- device frame: `device_pts3d` where the json has it, else the mean of the two cameras' 3D (the authors' README);
  each view's extrinsics (camera -> device) is the rigid fit of its 3D onto the device's over those 17 joints; a
  frame the fit leaves more than RIG_TOLERANCE off is a counted skip;
- images and 2D: one calibration for both eyes (--calibration), the MPI image pipeline (mask at --mask-radius 512,
  the calibration's image circle; the 1024 px square kept; resized to --size 256); each view's kp2d is the
  projection of its 3D through the stored camera (`kp2d_from_3d`), so that camera.project gives it. The
  dataset's own pts2d are checked against the calibrated lens: a joint more than --max-2d-error px off is counted
  (`counted.joints_2d_off`), a frame whose median joint is that far is an error naming the calibration (a wrong
  lens);
- counted skips: a frame lacking either image or its json, an unreadable json, a missing joint or a field that is
  not 2 or 3 finite numbers (named: file, joint, field), an image of the wrong size, a frame off the rigid rig.
  Errors naming the file and line: a split line with fewer than six path components or a category outside
  001-030, a sequence listed twice, a sequence folder that does not exist (--missing-sequences skip: a counted
  skip instead); a bad calibration names the file and key.
- action: the motion category's name (the authors' evaluate.py), action_category null; splits train / val / test.
"""

from __future__ import annotations

import json
import re
from functools import partial
from pathlib import Path, PurePosixPath
from typing import Iterator

import numpy as np

from ..camera import rigid_fit, transform_points
from ..data.recipe_runner import Chunk, Count, Skip
from ..data.sample import Sample, View, make_meta, views_meta
from ..errors import InputError
from ..skeleton import JOINTS, UNREALEGO_JOINTS, UNREALEGO_MAP, UNREALEGO_ROOT, map_joints
from .common import chunked, recipe_main, recipe_parser, run_recipe_main, sample_key
from .mpi_fisheye import MpiPipeline, add_mpi_arguments, parse_mpi_arguments

SOURCE = "unrealego"
SPLITS = {"train": "train", "validation": "val", "test": "test"}  # split file stem -> our split
VIEWS = ("left", "right")
MASK_RADIUS = 512.0  # px: the UnrealEgo calibration's imageCircleRadius
RIG_TOLERANCE = 1e-3  # m: how far the rigid camera -> device fit may leave a joint
MAX_2D_ERROR = 20.0  # px (1024 px frames): the dataset's pts2d against the calibrated lens
# motion category -> name (UnrealEgo evaluate.py get_dict_motion_category)
CATEGORIES = {f"{i:03d}": name for i, name in enumerate((
    "jumping", "falling_down", "exercising", "pulling", "singing", "rolling", "crawling", "laying",
    "sitting_on_the_ground", "crouching", "crouching_and_tuning", "crouching_to_standing",
    "crouching_and_moving_forward", "crouching_and_moving_backward", "crouching_and_moving_sideways",
    "standing_with_whole_body_movement", "standing_with_upper_body_movement", "standing_and_turning",
    "standing_to_crouching", "standing_and_moving_forward", "standing_and_moving_backward",
    "standing_and_moving_sideways", "dancing", "boxing", "wrestling", "soccer", "baseball", "basketball",
    "american_football", "golf"), 1)}
READ_JOINTS = UNREALEGO_JOINTS + (UNREALEGO_ROOT,)
PELVIS = READ_JOINTS.index(UNREALEGO_ROOT)
_IMAGE = re.compile(r"final_(\d+)\.png")
_JSON = re.compile(r"frame_(\d+)\.json")


def image_folder(sequence: Path, view: str) -> Path:
    """A sequence's image folder of one view."""
    return sequence / "fisheye_final_image" / f"camera_{view}"


def _frame_ids(folder: Path, pattern: re.Pattern) -> set[int]:
    """The frame ids of a folder's files matching `pattern` (none when there is no folder)."""
    return {int(m[1]) for p in folder.iterdir() if (m := pattern.fullmatch(p.name))} if folder.is_dir() else set()


def read_split(path: Path) -> list[tuple[int, tuple[str, ...]]]:
    """(line number, the sequence's six path components) per non-empty line of a split file; InputError naming
    the file and line for a line that names no sequence or a category outside 001-030."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not a readable split file: {e}") from None
    out = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        parts = PurePosixPath(line.strip().replace("\\", "/")).parts[-6:]
        if len(parts) < 6:
            raise InputError(f"{path}: line {n}: {line.strip()!r} names no <Env>/<Day|Night>/<HumanModel>/<Glasses>/"
                             "<category>/<motion> sequence")
        if parts[4] not in CATEGORIES:
            raise InputError(f"{path}: line {n}: motion category {parts[4]!r} is none of 001-030")
        out.append((n, parts))
    return out


def plan_chunks(root: Path, pose_root: Path, splits: list[str], chunk_size: int,
                missing: str) -> list[Chunk]:
    """Chunks of (sequence parts, image folder, json folder, [frame ids], [(skip reason, detail)]) per sequence
    of the split files; a sequence without a frame (no folder with --missing-sequences skip, or empty) is one
    counted skip."""
    chunks, listed = [], {}
    for stem in splits:
        split_file = root / f"{stem}.txt"
        if not split_file.is_file():
            raise FileNotFoundError(f"{split_file}: split file not found (--splits picks the splits to read)")
        for n, parts in read_split(split_file):
            where = f"{split_file}: line {n}"
            if parts in listed:
                raise InputError(f"{where}: sequence {'/'.join(parts)} is listed twice (also {listed[parts]})")
            listed[parts] = where
            folder = root.joinpath(*parts)
            if not folder.is_dir() and missing == "error":
                raise InputError(f"{where}: sequence folder {folder} not found (--missing-sequences skip counts it "
                                 "instead)")
            json_folder = pose_root.joinpath(*parts) / "json"
            frames = _frame_ids(json_folder, _JSON).union(*(_frame_ids(image_folder(folder, v), _IMAGE) for v in VIEWS))
            if not frames:
                reason = "sequence folder not found" if not folder.is_dir() else "sequence without frames"
                chunks.append(Chunk(SPLITS[stem], sample_key(*parts, "none"), (parts, "", "", [],
                                                                               [(reason, f"{where}: {folder}")])))
            for c, part in enumerate(chunked(sorted(frames), chunk_size)):
                chunks.append(Chunk(SPLITS[stem], sample_key(*parts, f"{c:04d}"),
                                    (parts, str(folder), str(json_folder), list(part), [])))
    return chunks


def _field(joints: dict, joint: str, name: str, size: int) -> np.ndarray | str:
    """joints[joint][name] as (size,) float64, or why it is not `size` finite numbers."""
    entry = joints.get(joint)
    if not isinstance(entry, dict):
        return f"joint {joint!r} missing"
    value = entry.get(name)
    ok = isinstance(value, list) and len(value) == size and all(type(v) in (int, float) for v in value)
    if not ok or not np.isfinite(value).all():
        return f"joint {joint!r} {name!r} is not {size} finite numbers: {value!r}"
    return np.array(value, np.float64)


def read_frame(path: Path) -> dict[str, np.ndarray] | Skip:
    """A per-frame json -> {"<view>" (17, 3) m, "device" (17, 3) m, "<view>_2d" (17, 2) px} over READ_JOINTS, and
    "from_device_pts3d"; or the Skip naming the file, joint and field that is missing or malformed."""
    if not path.is_file():
        return Skip("missing json", str(path))
    try:
        frame = json.loads(path.read_bytes())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        return Skip("unreadable json", f"{path}: {e}")
    joints = frame.get("joints") if isinstance(frame, dict) else None
    if not isinstance(joints, dict):
        return Skip("malformed json", f"{path}: no 'joints' object")
    with_device = isinstance(joints.get(UNREALEGO_ROOT), dict) and "device_pts3d" in joints[UNREALEGO_ROOT]
    fields = [(f"camera_{v}_pts3d", 3) for v in VIEWS] + [(f"camera_{v}_pts2d", 2) for v in VIEWS]
    out: dict[str, list] = {}
    for name, size in fields + ([("device_pts3d", 3)] if with_device else []):
        for joint in READ_JOINTS:
            value = _field(joints, joint, name, size)
            if isinstance(value, str):
                return Skip("missing or malformed joint", f"{path}: {value}")
            out.setdefault(name, []).append(value)
    cm = {v: np.stack(out[f"camera_{v}_pts3d"]) * 0.01 for v in VIEWS}
    device = np.stack(out["device_pts3d"]) * 0.01 if with_device else (cm["left"] + cm["right"]) / 2
    return {**cm, "device": device, **{f"{v}_2d": np.stack(out[f"camera_{v}_pts2d"]) for v in VIEWS},
            "from_device_pts3d": with_device}


def _ours(points: np.ndarray) -> np.ndarray:
    """(17, 3) READ_JOINTS values -> (16, 3) float32 in our joint order, by name."""
    return map_joints(points[:len(UNREALEGO_JOINTS)], UNREALEGO_JOINTS, UNREALEGO_MAP, JOINTS)[0]


def _rig(labels: dict[str, np.ndarray], view: str, json_path: Path) -> np.ndarray | Skip:
    """The (4, 4) camera -> device fit of a view's 3D onto the device's, or the Skip of a frame it leaves more than
    RIG_TOLERANCE off."""
    rig = rigid_fit(labels[view], labels["device"])
    residual = float(np.abs(transform_points(rig, labels[view]) - labels["device"]).max())
    if residual > RIG_TOLERANCE:
        return Skip("views off one rigid rig", f"{json_path}: camera_{view}_pts3d {residual * 1000:.1f} mm off the "
                                               "rigid fit onto the device's 3D")
    return rig


def _errors_2d(labels: dict[str, np.ndarray], view: str, pipeline: MpiPipeline, max_2d_error: float,
               calibration: str, json_path: Path) -> np.ndarray:
    """(17,) px between the dataset's pts2d of a view and the calibrated lens' projection of its 3D; InputError
    naming the calibration when their median exceeds max_2d_error (> 0)."""
    errors = np.linalg.norm(pipeline.camera.project(labels[view]) - labels[f"{view}_2d"], axis=1)
    if max_2d_error > 0 and np.median(errors) > max_2d_error:
        raise InputError(f"{calibration}: the 2D labels of {json_path} ({view}) lie a median "
                         f"{np.median(errors):.1f} px from this calibration's projection of their 3D (--max-2d-error "
                         f"{max_2d_error:g}): the wrong lens?")
    return errors


def produce(chunk: Chunk, pipeline: MpiPipeline, max_2d_error: float,
            calibration: str) -> Iterator[Sample | Skip | Count]:
    """A chunk's skips, then per frame a multi-view Sample (left / right, kp2d from the 3D, device-frame pose3d,
    pelvis3d) or its Skip; 2D labels over max_2d_error px are counted."""
    parts, folder, json_folder, frames, skips = chunk.payload
    rel = "/".join(parts)
    for reason, detail in skips:
        yield Skip(reason, detail)
    for frame in frames:
        json_path = Path(json_folder) / f"frame_{frame}.json"
        labels = read_frame(json_path)
        if isinstance(labels, Skip):
            yield labels
            continue
        images = {v: pipeline.image(image_folder(Path(folder), v) / f"final_{frame}.png") for v in VIEWS}
        rigs = {v: _rig(labels, v, json_path) for v in VIEWS}
        if skip := next((x for x in (*images.values(), *rigs.values()) if isinstance(x, Skip)), None):
            yield skip
            continue
        errors = {v: _errors_2d(labels, v, pipeline, max_2d_error, calibration, json_path) for v in VIEWS}
        for v in VIEWS:
            for _ in range(int((errors[v] > max_2d_error).sum()) if max_2d_error > 0 else 0):
                yield Count("joints_2d_off", f"{v}: over {max_2d_error:g} px from the calibrated lens")
        views = {v: View(kp2d=pipeline.kp2d(_ours(labels[v])), image=images[v], image_format=pipeline.image_format)
                 for v in VIEWS}
        meta = make_meta(SOURCE, chunk.split, None, subject=parts[2], sequence=rel, frame=frame,
                         action=CATEGORIES[parts[4]], action_category=None,
                         views=views_meta({v: (pipeline.stored_camera, rigs[v]) for v in VIEWS}),
                         environment=parts[0], light=parts[1], glasses=parts[3], category=parts[4], motion=parts[5],
                         kp2d_from_3d=True, pts2d_max_error_px={v: round(float(e.max()), 3) for v, e in errors.items()},
                         device_from="device_pts3d" if labels["from_device_pts3d"] else "camera_mean",
                         json_file=f"{rel}/json/frame_{frame}.json",
                         image_files={v: f"{rel}/fisheye_final_image/camera_{v}/final_{frame}.png" for v in VIEWS})
        yield Sample(key=sample_key(*parts, frame), kp2d=None, meta=meta, pose3d=_ours(labels["device"]),
                     pelvis3d=labels["device"][PELVIS].astype(np.float32), views=views, origin=str(json_path))


@recipe_main("unrealego.py")
def main(argv: list[str] | None = None) -> int:
    """unrealego.py ARGV: the UnrealEgo / UnrealEgo2 sequences of --splits -> multi-view shards with device-frame 3D
    in --out; exit status 0, or 2 on bad input (one line on stderr)."""
    p = recipe_parser("unrealego.py", "UnrealEgo / UnrealEgo2 stereo sequences -> multi-view shards with 3D in the "
                                      "device frame.")
    p.add_argument("--root", required=True, type=Path,
                   help="the UnrealEgoData folder (split files train.txt, validation.txt, test.txt and the sequences)")
    p.add_argument("--pose-root", type=Path, default=None,
                   help="folder holding the sequences' json/ folders when apart from the images (UnrealEgo2's "
                        "*_pose release; default: --root)")
    add_mpi_arguments(p, MASK_RADIUS)
    p.add_argument("--splits", nargs="+", choices=list(SPLITS), default=list(SPLITS),
                   help="split files to read (default all three)")
    p.add_argument("--max-2d-error", type=float, default=MAX_2D_ERROR,
                   help=f"px: a dataset 2D label farther than this from the calibrated projection is counted, a frame "
                        f"whose median is that far is an error (default {MAX_2D_ERROR:g}; 0: no check)")
    p.add_argument("--missing-sequences", choices=("error", "skip"), default="error",
                   help="a split line whose sequence folder is missing: an error (default) or a counted skip")
    args, pipeline = parse_mpi_arguments(p, argv)
    chunks = plan_chunks(args.root, args.pose_root or args.root, args.splits, args.chunk_size, args.missing_sequences)
    work = partial(produce, pipeline=pipeline, max_2d_error=args.max_2d_error, calibration=str(args.calibration))
    return run_recipe_main(args, SOURCE, chunks, work)

