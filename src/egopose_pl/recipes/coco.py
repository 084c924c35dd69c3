"""COCO person-keypoints recipe: annotations JSON + images -> one 2D-only Sample per person.

`python data_recipes/coco.py --annotations person_keypoints_val2017.json --images val2017/ --out DIR`

- square crop centred on the bbox centre, side = --bbox-scale (1.25) x max(bbox w, h), resized to
  --size (368); black padding where the box leaves the image;
- 17 COCO keypoints -> the 15 heatmap joints by name (skeleton.COCO_MAP): Neck = midpoint of the
  shoulders, labelled only when both are, with the lower of their two visibilities; toes absent (0);
  v=1 (occluded) and v=2 (visible) both kept as labelled; v=0 -> (0, 0, 0). A labelled keypoint that
  falls outside the crop keeps its v (heatmap targets give it no weight);
- camera: the nominal front-facing pinhole of common.front_facing_camera (f = size, centred); no 3D;
- keys: `coco_<image id>_<annotation id>`, or `coco_<image id>_n<position>` (the annotation's index in the
  file) for an annotation without an id;
- counted skips: iscrowd, no labelled keypoint, wrong keypoint count, non-finite values, bad
  visibility flag, empty bbox, an absurd bbox (common.box_problem), missing / unreadable image, image size
  disagreeing with the JSON, annotation of an unknown image id. An unreadable or malformed annotations
  file (an image entry without an integer id or a file_name, an annotation that is not an object) is an
  error naming it and the entry.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import numpy as np

from ..data.recipe_runner import Chunk, Skip
from ..data.sample import Sample, make_meta
from ..errors import InputError
from ..images import read_image
from ..skeleton import COCO_JOINTS, COCO_MAP, map_keypoints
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

SOURCE = "coco"


def load_annotations(path: Path) -> tuple[list[tuple[dict | None, list[tuple[int, dict]]]], tuple[str, ...]]:
    """-> [(image entry or None for unknown ids, its (position in the file, annotation) pairs)] sorted by image
    id, keypoint names. InputError naming the file and the entry for a malformed one."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: cannot read the annotations: {e}") from None
    if (not isinstance(data, dict) or not isinstance(data.get("images"), list)
            or not isinstance(data.get("annotations"), list)):
        raise InputError(f"{path}: not a COCO keypoints file (needs 'images' and 'annotations' lists)")
    names = COCO_JOINTS
    for i, cat in enumerate(data.get("categories", [])):
        if not isinstance(cat, dict):
            raise InputError(f"{path}: categories[{i}] is not an object")
        if cat.get("name") == "person" and cat.get("keypoints"):
            names = tuple(map(str, cat["keypoints"]))
    for i, img in enumerate(data["images"]):
        if not (isinstance(img, dict) and isinstance(img.get("id"), int) and isinstance(img.get("file_name"), str)):
            raise InputError(f"{path}: images[{i}] lacks an integer 'id' or a 'file_name' ({str(img)[:80]})")
    images = {img["id"]: img for img in data["images"]}
    by_image: dict = {}
    for pos, ann in enumerate(data["annotations"]):
        if not isinstance(ann, dict):
            raise InputError(f"{path}: annotations[{pos}] is not an object ({str(ann)[:80]})")
        by_image.setdefault(ann.get("image_id"), []).append((pos, ann))
    entries = [(images.get(i), anns) for i, anns in by_image.items()]
    entries.sort(key=lambda e: (e[0] is None, str(e[1][0][1].get("image_id"))))
    return entries, names


def _check(ann: dict, names: tuple[str, ...], where: str) -> Skip | np.ndarray:
    """An annotation -> (N, 3) keypoints, or the Skip it earns."""
    if ann.get("iscrowd", 0):
        return Skip("iscrowd", where)
    kp = ann.get("keypoints")
    if not isinstance(kp, list) or len(kp) != 3 * len(names):
        return Skip("wrong keypoint count", f"{where}: {len(kp) if isinstance(kp, list) else kp!r} values, "
                                            f"expected {3 * len(names)}")
    try:
        kp = np.asarray(kp, np.float64).reshape(len(names), 3)
        bbox = np.asarray(ann.get("bbox"), np.float64)
    except (ValueError, TypeError):
        return Skip("malformed keypoints or bbox", where)
    if bbox.shape != (4,):
        return Skip("malformed keypoints or bbox", where)
    if not (np.isfinite(kp).all() and np.isfinite(bbox).all()):
        return Skip("non-finite values", where)
    if not np.isin(kp[:, 2], (0, 1, 2)).all():
        return Skip("bad visibility flag", where)
    if not (kp[:, 2] > 0).any() or ann.get("num_keypoints", 1) == 0:
        return Skip("no labelled keypoints", where)
    if bbox[2] <= 0 or bbox[3] <= 0:
        return Skip("empty bbox", where)
    return kp


def produce(chunk: Chunk, images_dir: str, names: tuple[str, ...], size: int, bbox_scale: float,
            image_format: str, annotations: str) -> Iterator[Sample | Skip]:
    """A chunk's (image info, [(position, annotation)]) -> per good annotation a size x size person-crop Sample (15
    keypoints, front-facing camera), else its Skip."""
    for info, anns in chunk.payload:
        if info is None:
            for pos, ann in anns:
                yield Skip("annotation of an unknown image id",
                           f"{annotations} annotations[{pos}] (id {ann.get('id')}): image_id {ann.get('image_id')}")
            continue
        path = Path(images_dir) / info["file_name"]
        where = {pos: f"{annotations} annotations[{pos}] (id {ann.get('id')}, image {path.name})" for pos, ann in anns}
        checked = [(pos, ann, _check(ann, names, where[pos])) for pos, ann in anns]
        good = [(pos, ann, kp) for pos, ann, kp in checked if not isinstance(kp, Skip)]
        yield from (kp for _, _, kp in checked if isinstance(kp, Skip))
        if not good:
            continue
        image = read_image(path)
        problem = None
        if image is None:
            problem = Skip("missing image" if not path.exists() else "unreadable image", str(path))
        elif (info.get("width"), info.get("height")) not in ((None, None), (image.shape[1], image.shape[0])):
            problem = Skip("image size disagrees with the annotations",
                           f"{path}: {image.shape[1]}x{image.shape[0]}, "
                           f"JSON says {info.get('width')}x{info.get('height')}")
        if problem:
            yield from (problem for _ in good)
            continue
        camera = front_facing_camera(size)
        for pos, ann, kp in good:
            x, y, w, h = ann["bbox"]
            if problem := box_problem((x + w / 2, y + h / 2), max(w, h) * bbox_scale, image.shape):
                yield Skip(ABSURD_BOX, f"{where[pos]}: {problem}")
                continue
            kp15 = map_keypoints(kp, names, COCO_MAP)
            crop, kp15[:, :2], box = person_crop(image, (x + w / 2, y + h / 2), max(w, h) * bbox_scale, size,
                                                 kp15[:, :2], kp15[:, 2] > 0)
            meta = make_meta(SOURCE, chunk.split, camera, subject=str(info["id"]), sequence="", frame=int(info["id"]),
                             image_file=info["file_name"], annotation_id=ann.get("id"),
                             bbox=[float(v) for v in ann["bbox"]], crop_box=box)
            ann_key = ann["id"] if ann.get("id") is not None else f"n{pos}"
            yield Sample(key=sample_key(SOURCE, info["id"], ann_key), kp2d=kp15.astype(np.float32), meta=meta,
                         image=crop, image_format=image_format, origin=where[pos])


@recipe_main("coco.py")
def main(argv: list[str] | None = None) -> int:
    """coco.py ARGV: COCO person keypoints + images -> 2D-only person-crop shards in --out (split: --split, else from
    the file name); exit status 0, or 2 on bad input (one line on stderr)."""
    p = recipe_parser("coco.py", "COCO person keypoints -> 2D-only person-crop shards.")
    p.add_argument("--annotations", required=True, type=Path, help="person_keypoints_*.json")
    p.add_argument("--images", required=True, type=Path, help="folder holding the images of file_name")
    p.add_argument("--split", default=None,
                   help="split name (default: 'train' when the file name says train, else 'val')")
    p.add_argument("--bbox-scale", type=float, default=1.25, help="crop side / max(bbox w, h)")
    args = p.parse_args(argv)
    split = args.split or ("train" if "train" in args.annotations.name else "val")
    entries, names = load_annotations(args.annotations)
    chunks = [Chunk(split, f"{split}{i:05d}", part) for i, part in enumerate(chunked(entries, args.chunk_size))]
    produce_fn = partial(produce, images_dir=str(args.images), names=names, size=args.size,
                         bbox_scale=args.bbox_scale, image_format=args.image_format, annotations=args.annotations.name)
    return run_recipe_main(args, "coco", chunks, produce_fn)
