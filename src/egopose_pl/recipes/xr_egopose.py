"""xR-EgoPose recipe: the released layout -> shards of Samples.

`python data_recipes/xr_egopose.py --root ROOT --out DIR [--sets TrainSet TestSet ValSet]`

Layout (as released): ROOT/<Set>/<character>/env_00N/cam_down/{rgba,json}/ with
`rgba/<char>.rgba.<id>.png` and `json/<char>_<id>.json`. Per frame:
- rgba and json are paired by frame id (never by position); an unpaired file is a counted skip;
- joints are looked up by name (`mixamorig:` stripped) in the unordered raw list;
- `pts3d_fisheye` (cm, camera frame) -> pose3d in metres, all 16 joints;
- `pts2d_fisheye` (full-image px) -> kp2d for the 15 heatmap joints, mapped through the crop. A bad 2D
  label: non-finite, more than --far-outside px beyond the 1280x800 image, or more than --max-2d-error px
  from the projection of the 3D through the dataset lens (checked where that projection falls inside the
  image). A training frame with a bad 2D label, or a missing / null / malformed `pts2d_fisheye`, is a
  counted skip. Every val / test frame with usable 3D is kept (all are scored): a bad 2D label makes
  that joint unlabelled (counted in summary.json `counted.joints_unlabelled` per reason), and an
  unusable `pts2d_fisheye` is replaced by the projected 3D (`counted.frames_2d_from_3d` per reason);
- a missing / null / malformed / non-finite `pts3d_fisheye` is a counted skip in every split;
- the image is cropped crop x crop (default 800) centred on the principal point and resized to size x
  size (default 368); the stored camera is XR_EGOPOSE_RAW cropped and resized the same way, so
  stored_camera.project(pose3d) reproduces kp2d;
- visibility: 2 inside the stored image, 1 outside with the true (outside) x, y kept, 0 unlabelled (the
  dataset has no occlusion flags);
- split from the set folder (TrainSet -> train, TestSet -> test, ValSet -> val); a character of the
  official split lists found under another set is an error; the clip name gives the action category;
  `char_height` is kept in the json (None when missing or null).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from ..actions import action_category, clip_name
from ..camera import XR_EGOPOSE_RAW, centered_crop_box
from ..data.recipe_runner import Chunk, Count, Skip
from ..data.sample import Sample, make_meta
from ..errors import InputError
from ..images import crop_and_resize, read_image
from ..skeleton import HEATMAP_JOINTS, HEATMAP_TO_POSE, JOINTS
from .common import apply_affine, chunked, crop_camera, recipe_main, recipe_parser, run_recipe_main, sample_key

SOURCE = "xr_egopose"
SET_SPLITS = {"TrainSet": "train", "TestSet": "test", "ValSet": "val"}
OFFICIAL_SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("female_001_a_a", "female_002_a_a", "female_002_f_s", "female_003_a_a", "female_005_a_a",
              "female_006_a_a", "female_007_a_a", "female_009_a_a", "female_011_a_a", "female_014_a_a",
              "female_015_a_a", "male_003_f_s", "male_004_a_a", "male_005_a_a", "male_006_f_s", "male_007_a_a",
              "male_008_f_s", "male_009_a_a", "male_010_f_s", "male_011_f_s", "male_014_a_a"),
    "test": ("female_004_a_a", "female_008_a_a", "female_010_a_a", "female_012_a_a", "female_012_f_s",
             "male_001_a_a", "male_002_a_a", "male_004_f_s", "male_006_a_a", "male_007_f_s", "male_010_a_a",
             "male_014_f_s"),
    "val": ("male_008_a_a",),
}
CHARACTER_SPLIT = {c: s for s, chars in OFFICIAL_SPLITS.items() for c in chars}
JOINT_PREFIX = "mixamorig:"
_FRAME_JSON = re.compile(r"^(?P<char>.+)_(?P<frame>\d+)\.json$")
_FRAME_PNG = re.compile(r"^(?P<char>.+)\.rgba\.(?P<frame>\d+)\.png$")


@dataclass(frozen=True)
class Options:
    """Per-frame settings: crop side and stored size (px), image format, and the bad-2D thresholds far_outside and
    max_2d_error (px)."""

    crop: int = 800
    size: int = 368
    image_format: str = "jpg"
    far_outside: float = 300.0
    max_2d_error: float = 20.0


def _frame_ids(folder: Path, pattern: re.Pattern, char: str) -> set[int]:
    if not folder.is_dir():
        return set()
    out = set()
    for p in folder.iterdir():
        m = pattern.match(p.name)
        if m and m["char"] == char:
            out.add(int(m["frame"]))
    return out


def plan_chunks(root: Path, sets: Sequence[str], chunk_size: int) -> list[Chunk]:
    """One or more chunks per (set, character, env); payload (cam_down dir, set, character, env, frame ids).
    Frame ids are the union of json and png ids, so unpaired files reach the worker and get counted."""
    chunks = []
    for set_name in sets:
        if set_name not in SET_SPLITS:
            raise InputError(f"unknown set {set_name!r}; expected one of {sorted(SET_SPLITS)}")
        set_dir = root / set_name
        if not set_dir.is_dir():
            raise FileNotFoundError(f"{set_dir}: set folder not found")
        split = SET_SPLITS[set_name]
        for char_dir in sorted(p for p in set_dir.iterdir() if p.is_dir()):
            char = char_dir.name
            official = CHARACTER_SPLIT.get(char)
            if official is not None and official != split:
                raise InputError(f"{char_dir}: character {char} belongs to the official {official} split, "
                                 f"not {split}")
            for env_dir in sorted(p for p in char_dir.iterdir() if p.is_dir() and p.name.startswith("env_")):
                cam = env_dir / "cam_down"
                ids = sorted(_frame_ids(cam / "json", _FRAME_JSON, char) | _frame_ids(cam / "rgba", _FRAME_PNG, char))
                for i, part in enumerate(chunked(ids, chunk_size)):
                    chunks.append(Chunk(split, sample_key(set_name, char, env_dir.name, f"{i:04d}"),
                                        (str(cam), set_name, char, env_dir.name, list(part))))
    return chunks


def _field(d: dict, field: str, rows: int, n: int, path: Path) -> Skip | np.ndarray:
    """d[field] as a (rows, n) float array, or the Skip it earns."""
    value = d.get(field)
    if value is None:
        return Skip(f"missing or null {field}", str(path))
    try:
        arr = np.asarray(value, np.float64)
    except (ValueError, TypeError):
        return Skip(f"malformed {field}", str(path))
    if arr.shape != (rows, n):
        return Skip(f"{field} shape disagrees with the joints list",
                    f"{path}: {field} is {arr.shape}, joints list has {n}")
    return arr


def label_problems(kp2d: np.ndarray, pose3d: np.ndarray, path: Path, opts: Options) -> dict[int, Skip]:
    """Heatmap joint -> the Skip its 2D label (15, 2) full-image px earns, for the bad ones, worst kind
    first: non-finite, far outside the image, disagreeing with the projected 3D (16, 3) metres."""
    raw = XR_EGOPOSE_RAW
    finite = np.isfinite(kp2d).all(1)
    bad = {int(j): Skip("non-finite coordinates", f"{path}: {HEATMAP_JOINTS[j]}") for j in np.flatnonzero(~finite)}
    xy = np.where(finite[:, None], kp2d, 0.0)
    outside = np.max([-0.5 - xy[:, 0], xy[:, 0] - (raw.width - 0.5), -0.5 - xy[:, 1], xy[:, 1] - (raw.height - 0.5)], 0)
    for j in np.flatnonzero(outside > opts.far_outside):
        bad.setdefault(int(j), Skip("2D label far outside the image",
                                    f"{path}: {HEATMAP_JOINTS[j]} at ({xy[j, 0]:.0f}, {xy[j, 1]:.0f})"))
    projected = raw.project(pose3d[HEATMAP_TO_POSE])
    checked = raw.in_image(projected) & np.isfinite(projected).all(-1)
    err = np.where(checked, np.linalg.norm(xy - np.nan_to_num(projected), axis=-1), 0.0)
    for j in np.flatnonzero(err > opts.max_2d_error):
        bad.setdefault(int(j), Skip("2D label disagrees with the projected 3D",
                                    f"{path}: {HEATMAP_JOINTS[j]} off by {err[j]:.1f} px"))
    return bad


def parse_frame(d: dict, path: Path, opts: Options,
                scored: bool = False) -> Skip | tuple[np.ndarray, np.ndarray, list[Count]]:
    """A per-frame JSON -> (pose3d (16, 3) metres, kp2d (15, 2) full-image px, NaN where unlabelled, the
    Counts of its repairs), or a Skip. scored (val / test): bad 2D unlabels joints instead of skipping."""
    joints = d.get("joints")
    if not isinstance(joints, list) or not all(isinstance(j, dict) and isinstance(j.get("name"), str) for j in joints):
        return Skip("missing or malformed joints list", str(path))
    names = [j["name"][len(JOINT_PREFIX):] if j["name"].startswith(JOINT_PREFIX) else j["name"] for j in joints]
    where: dict[str, int] = {}
    for i, n in enumerate(names):
        if n in JOINTS and n in where:
            return Skip("duplicate joint name", f"{path}: {n}")
        where.setdefault(n, i)
    missing = [n for n in JOINTS if n not in where]
    if missing:
        return Skip("missing joint", f"{path}: {missing}")
    pts2d = _field(d, "pts2d_fisheye", 2, len(names), path)
    pts3d = _field(d, "pts3d_fisheye", 3, len(names), path)
    if isinstance(pts2d, Skip) and not scored:
        return pts2d
    if isinstance(pts3d, Skip):
        return pts3d
    pose3d = pts3d[:, [where[n] for n in JOINTS]].T / 100.0
    if not np.isfinite(pose3d).all():
        return Skip("non-finite coordinates", str(path))
    if isinstance(pts2d, Skip):
        return pose3d, XR_EGOPOSE_RAW.project(pose3d[HEATMAP_TO_POSE]), [Count("frames_2d_from_3d", pts2d.reason)]
    kp2d = pts2d[:, [where[n] for n in HEATMAP_JOINTS]].T
    bad = label_problems(kp2d, pose3d, path, opts)
    if bad and not scored:
        return next(iter(bad.values()))
    kp2d[list(bad)] = np.nan
    return pose3d, kp2d, [Count("joints_unlabelled", skip.reason) for skip in bad.values()]


def produce(chunk: Chunk, opts: Options) -> Iterator[Sample | Skip | Count]:
    """A chunk's frame ids -> per paired png / json a Sample (crop on the principal point resized to size, pose3d
    metres) after its repair Counts, or its Skip."""
    cam_dir, set_name, char, env, frames = chunk.payload
    cam_dir = Path(cam_dir)
    raw = XR_EGOPOSE_RAW
    x0, y0 = centered_crop_box(raw, opts.crop)
    for frame in frames:
        jpath = cam_dir / "json" / f"{char}_{frame:06d}.json"
        ppath = cam_dir / "rgba" / f"{char}.rgba.{frame:06d}.png"
        if not jpath.is_file():
            yield Skip("unpaired png (no json with its frame id)", str(ppath))
            continue
        if not ppath.is_file():
            yield Skip("unpaired json (no png with its frame id)", str(jpath))
            continue
        try:
            d = json.loads(jpath.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            yield Skip("unreadable json", f"{jpath}: {e}")
            continue
        if not isinstance(d, dict):
            yield Skip("unreadable json", f"{jpath}: not an object")
            continue
        parsed = parse_frame(d, jpath, opts, scored=chunk.split != "train")
        if isinstance(parsed, Skip):
            yield parsed
            continue
        pose3d, kp_raw, counts = parsed
        image = read_image(ppath)
        if image is None:
            yield Skip("unreadable image", str(ppath))
            continue
        if image.shape[:2] != (raw.height, raw.width):
            yield Skip("unexpected image size",
                       f"{ppath}: {image.shape[1]}x{image.shape[0]}, "
                       f"the lens is calibrated for {raw.width}x{raw.height}")
            continue
        image, affine = crop_and_resize(image, x0, y0, opts.crop, opts.size)
        camera = crop_camera(raw, x0, y0, opts.crop, opts.size)
        xy = apply_affine(affine, kp_raw)
        labelled = np.isfinite(xy).all(1)
        vis = np.where(labelled, np.where(camera.in_image(xy), 2.0, 1.0), 0.0)
        kp2d = np.concatenate([np.where(labelled[:, None], xy, 0.0), vis[:, None]], 1).astype(np.float32)
        action = d.get("action") if isinstance(d.get("action"), str) else None
        height = d.get("char_height")
        meta = make_meta(SOURCE, chunk.split, camera, subject=char, sequence=env, frame=frame,
                         action=clip_name(action) if action else None, action_category=action_category(action),
                         set=set_name, env=env, char_height=float(height) if isinstance(height, (int, float)) else None,
                         image_file=f"{set_name}/{char}/{env}/cam_down/rgba/{ppath.name}")
        yield from counts
        yield Sample(key=sample_key(char, env, f"{frame:06d}"), kp2d=kp2d, meta=meta, image=image,
                     pose3d=pose3d.astype(np.float32), image_format=opts.image_format, origin=str(jpath))


@recipe_main("xr_egopose.py")
def main(argv: list[str] | None = None) -> int:
    """xr_egopose.py ARGV: the --sets under --root -> shards in --out (split by set folder, official character splits
    checked); exit status 0, or 2 on bad input (one line on stderr)."""
    p = recipe_parser("xr_egopose.py", "xR-EgoPose released layout -> shards (official character splits).")
    p.add_argument("--root", required=True, type=Path, help="dataset root holding TrainSet/ TestSet/ ValSet/")
    p.add_argument("--sets", nargs="+", default=list(SET_SPLITS), choices=list(SET_SPLITS))
    p.add_argument("--crop", type=int, default=800, help="square crop side centred on the principal point (px)")
    p.add_argument("--far-outside", type=float, default=300.0,
                   help="a 2D label this many px beyond the 1280x800 image is bad (training frame skipped, "
                        "val / test joint unlabelled)")
    p.add_argument("--max-2d-error", type=float, default=20.0,
                   help="an in-image 2D label this far (px) from the projected 3D is bad (as --far-outside)")
    args = p.parse_args(argv)
    if not args.root.is_dir():
        p.error(f"--root {args.root}: not a directory")
    opts = Options(args.crop, args.size, args.image_format, args.far_outside, args.max_2d_error)
    chunks = plan_chunks(args.root, args.sets, args.chunk_size)
    return run_recipe_main(args, "xr_egopose", chunks, partial(produce, opts=opts))
