"""xR-EgoPose recipe: the released layout -> shards of Samples.

`python data_recipes/xr_egopose.py --root ROOT --out DIR [--sets TrainSet TestSet ValSet]`

Layout (as released): ROOT/<Set>/<character>/env_00N/cam_down/{rgba,json}/ with
`rgba/<char>.rgba.<id>.png` and `json/<char>_<id>.json`. Per frame:
- rgba and json are paired by frame id (never by position); an unpaired file is a counted skip;
- joints are looked up by name (`mixamorig:` stripped) in the unordered raw list;
- `pts3d_fisheye` (cm, camera frame) -> pose3d in metres, all 16 joints;
- `pts2d_fisheye` (full-image px) -> kp2d for the 15 heatmap joints, mapped through the crop; frames
  with a 2D label more than --far-outside px beyond the 1280x800 image, or whose 2D disagrees by more
  than --max-2d-error px with the projection of the 3D through the dataset lens (checked where that
  projection falls inside the image), are counted skips;
- the image is cropped crop x crop (default 800) centred on the principal point and resized to size x
  size (default 368); the stored camera is XR_EGOPOSE_RAW cropped and resized the same way, so
  stored_camera.project(pose3d) reproduces kp2d;
- visibility: 2 inside the stored image, 0 outside (the dataset has no occlusion flags);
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
from ..data.sample import Sample, make_meta
from ..data.shards import Chunk, Skip, run_recipe
from ..images import crop_and_resize, read_image
from ..skeleton import HEATMAP_JOINTS, JOINTS
from .common import apply_affine, check_options, chunked, crop_camera, finish, recipe_parser, sample_key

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
            raise ValueError(f"unknown set {set_name!r}; expected one of {sorted(SET_SPLITS)}")
        set_dir = root / set_name
        if not set_dir.is_dir():
            raise FileNotFoundError(f"{set_dir}: set folder not found")
        split = SET_SPLITS[set_name]
        for char_dir in sorted(p for p in set_dir.iterdir() if p.is_dir()):
            char = char_dir.name
            official = CHARACTER_SPLIT.get(char)
            if official is not None and official != split:
                raise ValueError(f"{char_dir}: character {char} belongs to the official {official} split, "
                                 f"not {split}")
            for env_dir in sorted(p for p in char_dir.iterdir() if p.is_dir() and p.name.startswith("env_")):
                cam = env_dir / "cam_down"
                ids = sorted(_frame_ids(cam / "json", _FRAME_JSON, char) | _frame_ids(cam / "rgba", _FRAME_PNG, char))
                for i, part in enumerate(chunked(ids, chunk_size)):
                    chunks.append(Chunk(split, sample_key(set_name, char, env_dir.name, f"{i:04d}"),
                                        (str(cam), set_name, char, env_dir.name, list(part))))
    return chunks


def parse_frame(d: dict, path: Path, opts: Options) -> Skip | tuple[np.ndarray, np.ndarray]:
    """A per-frame JSON -> (pose3d (16, 3) metres, kp2d (15, 2) full-image px), or a Skip."""
    joints = d.get("joints")
    if not isinstance(joints, list) or not all(isinstance(j, dict) and isinstance(j.get("name"), str) for j in joints):
        return Skip("missing or malformed joints list", str(path))
    names = [j["name"][len(JOINT_PREFIX):] if j["name"].startswith(JOINT_PREFIX) else j["name"] for j in joints]
    arrays = {}
    for field, dim in (("pts2d_fisheye", 2), ("pts3d_fisheye", 3)):
        value = d.get(field)
        if value is None:
            return Skip(f"missing or null {field}", str(path))
        try:
            arr = np.asarray(value, np.float64)
        except (ValueError, TypeError):
            return Skip(f"malformed {field}", str(path))
        if arr.shape != (dim, len(names)):
            return Skip(f"{field} shape disagrees with the joints list",
                        f"{path}: {field} is {arr.shape}, joints list has {len(names)}")
        arrays[field] = arr
    where: dict[str, int] = {}
    for i, n in enumerate(names):
        if n in JOINTS and n in where:
            return Skip("duplicate joint name", f"{path}: {n}")
        where.setdefault(n, i)
    missing = [n for n in JOINTS if n not in where]
    if missing:
        return Skip("missing joint", f"{path}: {missing}")
    pose3d = arrays["pts3d_fisheye"][:, [where[n] for n in JOINTS]].T / 100.0
    kp2d = arrays["pts2d_fisheye"][:, [where[n] for n in HEATMAP_JOINTS]].T
    if not (np.isfinite(pose3d).all() and np.isfinite(kp2d).all()):
        return Skip("non-finite coordinates", str(path))
    raw = XR_EGOPOSE_RAW
    outside = np.maximum.reduce([-0.5 - kp2d[:, 0], kp2d[:, 0] - (raw.width - 0.5),
                                 -0.5 - kp2d[:, 1], kp2d[:, 1] - (raw.height - 0.5), np.zeros(len(kp2d))])
    if (outside > opts.far_outside).any():
        j = int(np.argmax(outside))
        return Skip("2D label far outside the image",
                    f"{path}: {HEATMAP_JOINTS[j]} at ({kp2d[j, 0]:.0f}, {kp2d[j, 1]:.0f})")
    projected = raw.project(pose3d[[JOINTS.index(n) for n in HEATMAP_JOINTS]])
    checked = raw.in_image(projected) & np.isfinite(projected).all(-1)
    err = np.where(checked, np.linalg.norm(kp2d - np.nan_to_num(projected), axis=-1), 0.0)
    if (err > opts.max_2d_error).any():
        j = int(np.argmax(err))
        return Skip("2D label disagrees with the projected 3D",
                    f"{path}: {HEATMAP_JOINTS[j]} off by {err[j]:.1f} px")
    return pose3d, kp2d


def produce(chunk: Chunk, opts: Options) -> Iterator[Sample | Skip]:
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
        parsed = parse_frame(d, jpath, opts)
        if isinstance(parsed, Skip):
            yield parsed
            continue
        pose3d, kp_raw = parsed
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
        kp2d = np.concatenate([xy, np.where(camera.in_image(xy), 2.0, 0.0)[:, None]], 1).astype(np.float32)
        action = d.get("action") if isinstance(d.get("action"), str) else None
        height = d.get("char_height")
        meta = make_meta(SOURCE, chunk.split, camera, subject=char, sequence=env, frame=frame,
                         action=clip_name(action) if action else None, action_category=action_category(action),
                         set=set_name, env=env, char_height=float(height) if isinstance(height, (int, float)) else None,
                         image_file=f"{set_name}/{char}/{env}/cam_down/rgba/{ppath.name}")
        yield Sample(key=sample_key(char, env, f"{frame:06d}"), kp2d=kp2d, meta=meta, image=image,
                     pose3d=pose3d.astype(np.float32), image_format=opts.image_format)


def main(argv: list[str] | None = None) -> int:
    p = recipe_parser("xr_egopose.py", "xR-EgoPose released layout -> shards (official character splits).")
    p.add_argument("--root", required=True, type=Path, help="dataset root holding TrainSet/ TestSet/ ValSet/")
    p.add_argument("--sets", nargs="+", default=list(SET_SPLITS), choices=list(SET_SPLITS))
    p.add_argument("--crop", type=int, default=800, help="square crop side centred on the principal point (px)")
    p.add_argument("--far-outside", type=float, default=300.0,
                   help="skip frames with a 2D label this many px beyond the 1280x800 image")
    p.add_argument("--max-2d-error", type=float, default=20.0,
                   help="skip frames whose in-image 2D differs this much (px) from the projected 3D")
    args = p.parse_args(argv)
    if not args.root.is_dir():
        p.error(f"--root {args.root}: not a directory")
    opts = Options(args.crop, args.size, args.image_format, args.far_outside, args.max_2d_error)
    chunks = plan_chunks(args.root, args.sets, args.chunk_size)
    check_options(args.out, "xr_egopose", args)
    summary = run_recipe(args.out, chunks, partial(produce, opts=opts), workers=args.workers,
                         max_count=args.max_count, desc="xr_egopose")
    return finish(summary, args.out)
