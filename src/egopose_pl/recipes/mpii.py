"""MPII Human Pose recipe: annotations (JSON re-encoding or the original .mat) + images -> 2D-only Samples.

`python data_recipes/mpii.py --annotations train.json|mpii_human_pose_v1_u12_1.mat --images images/ --out DIR`

- JSON re-encoding (list of {image, center, scale, joints[16][2], joints_vis[16]}): joints_vis 1 ->
  labelled (stored visibility 2: the re-encoding folds occluded joints into labelled), 0 -> 0.
- Original .mat (scipy.io.loadmat): RELEASE.annolist(i).image.name, .annorect(j).{objpos.{x,y}, scale,
  annopoints.point(k).{id, x, y, is_visible}}, RELEASE.img_train(i). is_visible 0 -> visibility 1
  (occluded), 1 or empty -> 2. Split from img_train (1 train, 0 test; test people carry no joints and
  are counted skips, as are people without annopoints); --split overrides the JSON's split only.
- Coordinates are MATLAB 1-based: 1 is subtracted once from joints and centre. Person box: square of
  side scale x 200 px (x --box-scale, default 1) centred on the centre, resized to --size (368).
- 16 MPII joints -> 15 heatmap joints by name (skeleton.MPII_MAP: Neck <- thorax, no toes); unlabelled
  joints are (0, 0, 0). Camera: common.front_facing_camera (nominal pinhole, f = size); no 3D.
- counted skips: wrong joint count, non-finite values, bad scale or centre, no labelled joint, missing /
  unreadable image. An unreadable annotations file is an error naming it.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ..data.recipe_runner import Chunk, Skip
from ..data.sample import Sample, make_meta
from ..errors import InputError
from ..images import read_image
from ..skeleton import MPII_JOINTS, MPII_MAP, map_keypoints
from .common import (
    ABSURD_BOX,
    box_problem,
    chunked,
    front_facing_camera,
    person_crop,
    recipe_main,
    recipe_parser,
    run_recipe_main,
    sample_key,
)

SOURCE = "mpii"
NUM_MPII = len(MPII_JOINTS)  # 16


def _records_from_json(path: Path, split: str) -> list[dict[str, Any]]:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: cannot read the annotations: {e}") from None
    if not isinstance(data, list):
        raise InputError(f"{path}: expected a list of people (the MPII JSON re-encoding)")
    seen: Counter = Counter()
    out = []
    for i, p in enumerate(data):
        if not isinstance(p, dict) or not isinstance(p.get("image"), str):
            raise InputError(f"{path}: entry {i} is not a person record with an 'image' file name")
        vis = p.get("joints_vis")
        try:
            vis = [2 if float(v) > 0 else 0 for v in vis]
        except (TypeError, ValueError):
            vis = None
        out.append({"image": p["image"], "person": seen[p["image"]], "center": p.get("center"), "scale": p.get("scale"),
                    "joints": p.get("joints"), "vis": vis, "split": split, "where": f"{path.name} entry {i}"})
        seen[p["image"]] += 1
    return out


def _as_list(x) -> list:
    """A loadmat(squeeze_me=True) value -> list of its elements (a lone struct is squeezed to itself)."""
    if isinstance(x, np.ndarray):
        return list(x.ravel())
    return [] if x is None else [x]


def _empty(x) -> bool:
    return x is None or (isinstance(x, np.ndarray) and x.size == 0)


def _mat_visibility(v) -> int:
    if _empty(v):
        return 2
    v = np.asarray(v).ravel()[0]
    try:
        return 1 if int(float(v)) == 0 else 2
    except (TypeError, ValueError):
        return 2


def _records_from_mat(path: Path) -> list[dict[str, Any]]:
    import scipy.io

    try:
        release = scipy.io.loadmat(str(path), squeeze_me=True, struct_as_record=False)["RELEASE"]
        annolist, img_train = _as_list(release.annolist), np.atleast_1d(release.img_train).ravel()
    except (OSError, ValueError, KeyError, AttributeError, NotImplementedError) as e:
        raise InputError(f"{path}: not a readable MPII RELEASE .mat: {e}") from None
    if len(img_train) != len(annolist):
        raise InputError(f"{path}: img_train has {len(img_train)} entries, annolist {len(annolist)}")
    out = []
    for i, (ann, train) in enumerate(zip(annolist, img_train)):
        name = ann.image.name
        split = "train" if int(train) else "test"
        for j, rect in enumerate(_as_list(getattr(ann, "annorect", None))):
            where = f"{path.name} annolist({i + 1}).annorect({j + 1}) [{name}]"
            rec = {"image": name, "person": j, "split": split, "where": where, "center": None,
                   "scale": getattr(rect, "scale", None), "joints": None, "vis": None}
            objpos = getattr(rect, "objpos", None)
            if not _empty(objpos) and hasattr(objpos, "x"):
                rec["center"] = [objpos.x, objpos.y]
            annopoints = getattr(rect, "annopoints", None)
            if not _empty(annopoints) and hasattr(annopoints, "point"):
                joints, vis = np.full((NUM_MPII, 2), -1.0), [0] * NUM_MPII
                for pt in _as_list(annopoints.point):
                    k = int(pt.id)
                    if not 0 <= k < NUM_MPII:
                        joints = None
                        break
                    joints[k] = [pt.x, pt.y]
                    vis[k] = _mat_visibility(getattr(pt, "is_visible", None))
                rec["joints"], rec["vis"] = (joints.tolist(), vis) if joints is not None else ("bad id", None)
            out.append(rec)
    return out


def load_records(path: Path, split: str | None) -> list[dict[str, Any]]:
    """Normalised people: image, person, split, center/joints 1-based, scale, vis (0/1/2 per joint)."""
    if path.suffix.lower() == ".mat":
        return _records_from_mat(path)
    name = path.name.lower()
    return _records_from_json(path, split or ("val" if "val" in name else "train"))


def _check(rec: dict[str, Any]) -> Skip | tuple[np.ndarray, np.ndarray, float]:
    """-> ((16, 3) 0-based keypoints, (2,) 0-based centre, box side before --box-scale), or a Skip."""
    where = rec["where"]
    if rec["joints"] is None:
        return Skip("no joint annotation", where)
    try:
        joints = np.asarray(rec["joints"], np.float64)
        vis = np.asarray(rec["vis"], np.float64)
    except (TypeError, ValueError):
        return Skip("wrong joint count", where)
    if joints.shape != (NUM_MPII, 2) or vis.shape != (NUM_MPII,):
        return Skip("wrong joint count", f"{where}: joints {joints.shape}, joints_vis {vis.shape}")
    try:
        center = np.asarray(rec["center"], np.float64).reshape(2)
        scale = float(rec["scale"])
    except (TypeError, ValueError):
        return Skip("bad scale or centre", where)
    if not (np.isfinite(joints[vis > 0]).all() and np.isfinite(center).all() and np.isfinite(scale)):
        return Skip("non-finite values", where)
    if scale <= 0:
        return Skip("bad scale or centre", f"{where}: scale {scale}")
    if not (vis > 0).any():
        return Skip("no labelled joint", where)
    kp = np.concatenate([np.where(vis[:, None] > 0, joints - 1.0, 0.0), vis[:, None]], 1)
    return kp, center - 1.0, scale * 200.0


def produce(chunk: Chunk, images_dir: str, size: int, box_scale: float, image_format: str) -> Iterator[Sample | Skip]:
    """A chunk's people -> per good record a size x size person-crop Sample (15 keypoints, front-facing camera), else
    its Skip; consecutive records of one image read it once."""
    camera = front_facing_camera(size)
    cache: tuple[str, np.ndarray | None] = ("", None)
    for rec in chunk.payload:
        checked = _check(rec)
        if isinstance(checked, Skip):
            yield checked
            continue
        kp16, center, side = checked
        path = Path(images_dir) / rec["image"]
        if cache[0] != str(path):
            cache = (str(path), read_image(path))
        image = cache[1]
        if image is None:
            yield Skip("missing image" if not path.exists() else "unreadable image", f"{path} ({rec['where']})")
            continue
        if problem := box_problem(center, side * box_scale, image.shape):
            yield Skip(ABSURD_BOX, f"{rec['where']}: {problem}")
            continue
        kp15 = map_keypoints(kp16, MPII_JOINTS, MPII_MAP)
        crop, kp15[:, :2], box = person_crop(image, center, side * box_scale, size, kp15[:, :2], kp15[:, 2] > 0)
        stem = Path(rec["image"]).stem
        meta = make_meta(SOURCE, rec["split"], camera, subject=stem, sequence="", frame=rec["person"],
                         image_file=rec["image"], person=rec["person"], crop_box=box)
        yield Sample(key=sample_key(SOURCE, stem, rec["person"]), kp2d=kp15.astype(np.float32), meta=meta,
                     image=crop, image_format=image_format, origin=rec["where"])


@recipe_main("mpii.py")
def main(argv: list[str] | None = None) -> int:
    """mpii.py ARGV: MPII annotations (JSON or .mat) + images -> 2D-only person-crop shards in --out, chunks per
    split; exit status 0, or 2 on bad input (one line on stderr)."""
    p = recipe_parser("mpii.py", "MPII Human Pose (JSON re-encoding or original .mat) -> 2D-only person-crop shards.")
    p.add_argument("--annotations", required=True, type=Path, help="the JSON re-encoding or the RELEASE .mat")
    p.add_argument("--images", required=True, type=Path, help="folder holding the images")
    p.add_argument("--split", default=None,
                   help="split of a JSON file (default: 'val' when its name says val, else 'train'); "
                        ".mat splits come from img_train")
    p.add_argument("--box-scale", type=float, default=1.0, help="crop side / (scale x 200 px)")
    args = p.parse_args(argv)
    records = load_records(args.annotations, args.split)
    chunks = []
    for split in sorted({r["split"] for r in records}):
        mine = [r for r in records if r["split"] == split]
        chunks += [Chunk(split, f"{split}{i:05d}", part) for i, part in enumerate(chunked(mine, args.chunk_size))]
    produce_fn = partial(produce, images_dir=str(args.images), size=args.size, box_scale=args.box_scale,
                         image_format=args.image_format)
    return run_recipe_main(args, "mpii", chunks, produce_fn)
