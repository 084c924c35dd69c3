"""Helpers shared by the recipes: argument parsing, the one error path of every recipe's main (recipe_main),
square person crops with the 2D labels and the camera following, the bound on person boxes, sample keys.

Pixel convention: pixel centres at integer coordinates (as in camera.py). A crop box is (x0, y0, side)
in source pixels: image[y0:y0+side, x0:x0+side], padded with black where it leaves the image (see
egopose_pl.images.crop_and_resize).
"""

from __future__ import annotations

import argparse
import functools
import json
import pickle
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..camera import Camera, Pinhole
from ..data.recipe_runner import print_summary, run_recipe, write_json
from ..errors import InputError
from ..images import crop_and_resize

DEFAULT_SIZE = 368
MAX_BOX_FACTOR = 4.0  # a person box's side is at most this many times the image's longer side
ABSURD_BOX = "absurd box (not finite, far larger than the image, or centred outside it)"  # box_problem's Skip


def recipe_main(prog: str) -> Callable:
    """Decorator of a recipe's `main(argv) -> int`: bad input (InputError, OSError, a refused or unreadable
    pickle), also raised in a worker process, is one line `<prog>: error: <message naming the file>` on
    stderr and exit status 2."""

    def decorate(main: Callable[[list[str] | None], int]) -> Callable[[list[str] | None], int]:
        @functools.wraps(main)
        def run(argv: list[str] | None = None) -> int:
            try:
                return main(argv)
            except (InputError, OSError, pickle.UnpicklingError) as e:
                print(f"{prog}: error: {e}", file=sys.stderr)
                return 2

        return run

    return decorate


def recipe_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """argparse parser with the options every recipe has: --out, --workers, --size, --image-format,
    --chunk-size, --max-count."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--out", required=True, type=Path, help="output directory for shards, index.json, summary.json")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    p.add_argument("--size", type=int, default=DEFAULT_SIZE, help=f"stored image side in px (default {DEFAULT_SIZE})")
    p.add_argument("--image-format", choices=("jpg", "png"), default="jpg", help="stored image encoding")
    p.add_argument("--chunk-size", type=int, default=500,
                   help="samples per resumable chunk "
                        "(memory stays flat; a killed run redoes at most one chunk per worker)")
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
        try:
            old = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(f"{path}: not a readable {OPTIONS_FILE}: {e}; use a fresh --out") from None
        if not isinstance(old, dict):
            raise InputError(f"{path}: not a {OPTIONS_FILE} (a JSON object); use a fresh --out")
        if old != record:
            changed = sorted(k for k in set(old.get("options", {})) | set(record["options"])
                             if old.get("options", {}).get(k) != record["options"].get(k))
            raise InputError(f"{path}: {out} holds a {old.get('recipe')} run with other options "
                             f"(differs in {changed or ['recipe']}); rerun with the same options to resume, "
                             f"or use a fresh --out")
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, record, indent=1)  # atomic: processes starting together (ranks)


def run_recipe_main(args: argparse.Namespace, recipe: str, chunks: Sequence, produce: Callable) -> int:
    """A recipe main's end: record or check the options (check_options), run the chunks into args.out with
    args.workers / args.max_count, print the summary (also written to OUT/summary.json); exit code 0."""
    check_options(args.out, recipe, args)
    summary = run_recipe(args.out, chunks, produce, workers=args.workers, max_count=args.max_count, desc=recipe)
    print_summary(summary, args.out)
    return 0


_KEY_BAD = re.compile(r"[^A-Za-z0-9_]+")


def sample_key(*parts: object) -> str:
    """A webdataset-safe key (letters, digits, '_') from parts joined by '_'."""
    return _KEY_BAD.sub("_", "_".join(str(p) for p in parts)).strip("_")


def square_box(center: Sequence[float], side: float) -> tuple[int, int, int]:
    """Integer (x0, y0, side) of a square of `side` px centred on `center` (x, y) in pixel-centre
    coordinates (the box's centre lands within half a pixel of `center`)."""
    side_i = max(1, round(float(side)))
    x0 = round(float(center[0]) + 0.5 - side_i / 2)
    y0 = round(float(center[1]) + 0.5 - side_i / 2)
    return x0, y0, side_i


def crop_camera(camera: Camera, x0: int, y0: int, side: int, size: int) -> Camera:
    """Camera of the square crop (x0, y0, side) resized to size x size."""
    return camera.crop(x0, y0, side, side).resize(size, size)


def apply_affine(affine: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(..., 2) pixels through a (2, 3) affine."""
    xy = np.asarray(xy, np.float64)
    return xy @ affine[:, :2].T + affine[:, 2]


def box_problem(center: Sequence[float], side: float, image_shape: Sequence[int]) -> str | None:
    """Why a person box (centre (x, y) and side in source px) is absurd for an image of `image_shape` (H, W,
    ...): a side that is not finite and positive or more than MAX_BOX_FACTOR times the image's longer side,
    or a centre outside the image; None when it is not."""
    h, w = image_shape[:2]
    x, y = (float(v) for v in center)
    if not (np.isfinite([x, y, side]).all() and side > 0):
        return f"box centre ({x}, {y}), side {side}"
    if side > MAX_BOX_FACTOR * max(h, w):
        return f"box side {side:.0f} px, more than {MAX_BOX_FACTOR:g} x the {w}x{h} image"
    if not (-0.5 <= x < w - 0.5 and -0.5 <= y < h - 0.5):
        return f"box centre ({x:.0f}, {y:.0f}) outside the {w}x{h} image"
    return None


def person_crop(image: np.ndarray, center: Sequence[float], side: float, size: int, xy: np.ndarray,
                labelled: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """The square person crop of COCO, MPII and Human3.6M, with its 2D labels.

    The box is square_box(center, side) (centre (x, y) and side in source px), cut from `image`
    (H, W, 3) and resized to size x size (crop_and_resize). Returns the (size, size, 3) crop, the
    (N, 2) float64 points `xy` (source px) in stored px where `labelled` (N,) bool and 0 elsewhere,
    and the box [x0, y0, side] in integer source px (the camera follows with crop_camera(camera,
    *box, size)).
    """
    x0, y0, side_px = square_box(center, side)
    crop, affine = crop_and_resize(image, x0, y0, side_px, size)
    xy = np.where(labelled[:, None], apply_affine(affine, xy), 0.0)
    return crop, xy, [x0, y0, side_px]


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
