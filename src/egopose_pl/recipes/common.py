"""Helpers shared by the real-data recipes: argument parsing, image reading, square person crops with
the camera adjusted, sample keys.

Pixel convention: pixel centres at integer coordinates (as in camera.py). A crop box is (x0, y0, side)
in source pixels: image[y0:y0+side, x0:x0+side], padded with black where it leaves the image.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..camera import Camera, Pinhole
from ..data.sample import decode_image
from ..data.shards import RecipeSummary, print_summary

DEFAULT_SIZE = 368


def recipe_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """argparse parser with the options every recipe has: --out, --workers, --size, --image-format,
    --chunk-size, --max-count."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--out", required=True, type=Path, help="output directory for shards, index.json, summary.json")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    p.add_argument("--size", type=int, default=DEFAULT_SIZE, help=f"stored image side in px (default {DEFAULT_SIZE})")
    p.add_argument("--image-format", choices=("jpg", "png"), default="jpg", help="stored image encoding")
    p.add_argument("--chunk-size", type=int, default=500,
                   help="samples per resumable chunk (memory stays flat; a killed run redoes at most one chunk per worker)")
    p.add_argument("--max-count", type=int, default=1000, help="samples per shard at most")
    return p


OPTIONS_FILE = "recipe.json"


def _plain(v):
    if isinstance(v, Path):
        return str(v.resolve())
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def check_options(out: Path, recipe: str, args: argparse.Namespace) -> None:
    """Record the options of a run in OUT/recipe.json; refuse to resume a run made with other options
    (finished chunks of both would mix). --out and --workers may change between runs."""
    record = {"recipe": recipe, "options": {k: _plain(v) for k, v in sorted(vars(args).items())
                                            if k not in ("out", "workers")}}
    path = Path(out) / OPTIONS_FILE
    if path.exists():
        old = json.loads(path.read_text())
        if old != record:
            changed = sorted(k for k in set(old.get("options", {})) | set(record["options"])
                             if old.get("options", {}).get(k) != record["options"].get(k))
            raise ValueError(f"{path}: {out} holds a {old.get('recipe')} run with other options "
                             f"(differs in {changed or ['recipe']}); rerun with the same options to resume, "
                             f"or use a fresh --out")
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1))


def finish(summary: RecipeSummary, out: Path) -> int:
    """Print the summary (also written to OUT/summary.json); exit code 0."""
    print_summary(summary, out)
    return 0


_KEY_BAD = re.compile(r"[^A-Za-z0-9_]+")


def sample_key(*parts: object) -> str:
    """A webdataset-safe key (letters, digits, '_') from parts joined by '_'."""
    return _KEY_BAD.sub("_", "_".join(str(p) for p in parts)).strip("_")


def read_image(path: str | Path) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB of a JPEG/PNG (alpha dropped, 16-bit scaled to 8), None when the file is
    missing, unreadable or does not decode."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    return decode_image(data) if data else None


def square_box(center: Sequence[float], side: float) -> tuple[int, int, int]:
    """Integer (x0, y0, side) of a square of `side` px centred on `center` (x, y) in pixel-centre
    coordinates (the box's centre lands within half a pixel of `center`)."""
    side_i = max(1, int(round(float(side))))
    x0 = int(round(float(center[0]) + 0.5 - side_i / 2))
    y0 = int(round(float(center[1]) + 0.5 - side_i / 2))
    return x0, y0, side_i


def box_affine(x0: int, y0: int, side: int, size: int) -> np.ndarray:
    """(2, 3) source -> stored pixel affine of the square crop (x0, y0, side) resized to size x size
    (pixel-centre aligned like cv2.resize and Camera.resize)."""
    s = size / side
    return np.array([[s, 0.0, s * (0.5 - x0) - 0.5], [0.0, s, s * (0.5 - y0) - 0.5]])


def crop_camera(camera: Camera, x0: int, y0: int, side: int, size: int) -> Camera:
    """Camera of the square crop (x0, y0, side) resized to size x size."""
    return camera.crop(x0, y0, side, side).resize(size, size)


def crop_and_resize(image: np.ndarray, x0: int, y0: int, side: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Crop (x0, y0, side) of `image` (H, W, 3), resized to size x size.

    Returns the (size, size, 3) image and the (2, 3) source -> stored pixel affine (box_affine). A box
    inside the image is cut and resized with INTER_AREA (downscaling) or INTER_LINEAR; a box leaving
    the image goes through cv2.warpAffine with black padding (same geometry).
    """
    h, w = image.shape[:2]
    affine = box_affine(x0, y0, side, size)
    if x0 >= 0 and y0 >= 0 and x0 + side <= w and y0 + side <= h:
        interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
        out = cv2.resize(image[y0:y0 + side, x0:x0 + side], (size, size), interpolation=interp)
    else:
        out = cv2.warpAffine(image, affine, (size, size), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    return np.ascontiguousarray(out), affine


def apply_affine(affine: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(..., 2) pixels through a (2, 3) affine."""
    xy = np.asarray(xy, np.float64)
    return xy @ affine[:, :2].T + affine[:, 2]


def front_facing_camera(size: int) -> Pinhole:
    """The nominal camera recorded for 2D-only front-facing person crops (COCO, MPII): an undistorted
    pinhole with f = size px (about 53 deg field of view) and the principal point at the crop centre.
    Nothing is projected through it; it only tells downstream code the sample is front-facing."""
    c = (size - 1) / 2
    return Pinhole(fx=float(size), fy=float(size), cx=c, cy=c, width=size, height=size)


def chunked(items: Sequence, size: int) -> list[Sequence]:
    """Consecutive slices of at most `size` items."""
    size = max(1, int(size))
    return [items[i:i + size] for i in range(0, len(items), size)]
