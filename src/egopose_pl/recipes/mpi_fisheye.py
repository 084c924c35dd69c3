"""What the MPI egocentric recipes share (Mo2Cap2 test set, SceneEgo, EgoPW): one head-mounted 1280x1024
OCamCalib fisheye (camera.ocam_from_json), the 15 Mo2Cap2 joints, and the MPI image pipeline.

MPI image pipeline: pixels farther than --mask-radius (509 px) from the principal point blacked out, the
centred H x H square cut (128 px off each side of a 1280x1024 frame), resized to --size (256); the stored
camera is the calibrated one cropped and resized the same way, so stored_camera.project(pose3d) gives kp2d.
These datasets' labels are 3D only: kp2d is the projection of the 3D through the stored camera (visibility 2
inside the stored image and the image circle, 1 outside, 0 where it does not project), flagged by
`kp2d_from_3d` in the json.
"""

from __future__ import annotations

import argparse
import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import safe_pickle
from ..camera import OCam, ocam_from_json
from ..data.recipe_runner import Skip
from ..data.sample import Sample, make_meta
from ..errors import InputError
from ..images import crop_and_resize, read_image
from ..skeleton import HEATMAP_TO_POSE, JOINTS, MO2CAP2_JOINTS, MO2CAP2_MAP, map_joints
from .common import crop_camera

MASK_RADIUS = 509.0  # px: the MPI pipeline's image circle
DEFAULT_SIZE = 256


def add_mpi_arguments(p: argparse.ArgumentParser, mask_radius: float = MASK_RADIUS) -> None:
    """--calibration (required), --mask-radius (default `mask_radius`); --size defaults to the MPI pipeline's 256."""
    p.add_argument("--calibration", required=True, type=Path,
                   help="OCamCalib calibration JSON of the head-mounted camera (MPI or UnrealEgo keys)")
    p.add_argument("--mask-radius", type=float, default=mask_radius,
                   help=f"black out pixels farther than this from the principal point (px; default {mask_radius:g}, "
                        "0: no mask)")
    p.set_defaults(size=DEFAULT_SIZE)


def parse_mpi_arguments(p: argparse.ArgumentParser, argv: list[str] | None) -> tuple[argparse.Namespace, MpiPipeline]:
    """Parse a recipe's argv (p has --root and add_mpi_arguments' options); a --root that is not a folder is
    p.error; returns the arguments and the MPI pipeline of their calibration (InputError naming a bad file)."""
    args = p.parse_args(argv)
    if not args.root.is_dir():
        p.error(f"--root {args.root}: not a directory")
    return args, MpiPipeline(load_calibration(args.calibration), args.size, args.mask_radius, args.image_format)


def load_calibration(path: Path) -> OCam:
    """The calibration JSON -> OCam; a bad file is an InputError naming the file and the key."""
    try:
        return ocam_from_json(path)
    except ValueError as e:
        raise InputError(str(e)) from None


def read_json_ints(path: Path, keys: tuple[str, ...]) -> dict[str, int]:
    """A JSON object's integer `keys` (e.g. SceneEgo's syn.json {"ego", "ext"}); InputError naming file and key."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not a readable JSON file: {e}") from None
    if not isinstance(d, dict):
        raise InputError(f"{path}: expected a JSON object with {list(keys)}")
    for k in keys:
        if type(d.get(k)) is not int:
            raise InputError(f"{path}: key {k!r} must be an integer, got {d.get(k)!r}")
    return {k: d[k] for k in keys}


def load_entries(path: Path) -> list[dict]:
    """A label pickle (SceneEgo, EgoPW) as a list of dicts, read with the restricted
    unpickler; InputError naming the file and the entry."""
    entries = safe_pickle.load(path)
    if not isinstance(entries, list):
        raise InputError(f"{path}: expected a list of per-frame dicts, got {type(entries).__name__}")
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise InputError(f"{path}: entry {i} is a {type(e).__name__}, not a dict")
    return entries


def pose15(value: Any, scale: float = 1.0) -> np.ndarray | None:
    """A (15, 3) Mo2Cap2-order pose (any nesting numpy accepts) times `scale` -> float64 metres, or None when
    it is not 15 x 3 finite numbers."""
    try:
        arr = np.asarray(value, np.float64) * scale
    except (ValueError, TypeError):
        return None
    return arr if arr.shape == (len(MO2CAP2_JOINTS), 3) and np.isfinite(arr).all() else None


@dataclass(frozen=True)
class MpiPipeline:
    """The calibrated camera (its size: the expected image size), stored side, mask radius (px), image format."""

    camera: OCam
    size: int = DEFAULT_SIZE
    mask_radius: float = MASK_RADIUS
    image_format: str = "jpg"

    @property
    def box(self) -> tuple[int, int, int]:
        """(x0, y0, side) of the centred square crop of the calibrated image."""
        w, h = self.camera.width, self.camera.height
        side = min(w, h)
        return (w - side) // 2, (h - side) // 2, side

    @functools.cached_property
    def stored_camera(self) -> OCam:
        return crop_camera(self.camera, *self.box, self.size)

    @functools.cached_property
    def _mask(self) -> np.ndarray | None:
        """(H, W) bool, True inside the image circle; None without a mask."""
        if self.mask_radius <= 0:
            return None
        yy, xx = np.mgrid[0:self.camera.height, 0:self.camera.width]
        return np.hypot(xx - self.camera.cx, yy - self.camera.cy) <= self.mask_radius

    def image(self, image_path: Path) -> np.ndarray | Skip:
        """The stored (size, size, 3) image of a raw frame (masked, cropped, resized), or the Skip of a missing,
        unreadable or wrong-size image."""
        image = read_image(image_path)
        if image is None:
            return Skip("missing image" if not Path(image_path).exists() else "unreadable image", str(image_path))
        cam = self.camera
        if image.shape[:2] != (cam.height, cam.width):
            return Skip("unexpected image size", f"{image_path}: {image.shape[1]}x{image.shape[0]}, the calibration "
                                                 f"is for {cam.width}x{cam.height}")
        if self._mask is not None:
            image = np.where(self._mask[..., None], image, 0).astype(np.uint8)
        x0, y0, side = self.box
        return crop_and_resize(image, x0, y0, side, self.size)[0]

    def kp2d(self, pose3d: np.ndarray) -> np.ndarray:
        """(15, 3) kp2d of a (16, 3) camera-frame pose (metres): its projection through the stored camera,
        visibility 2 inside the stored image and the image circle, 1 outside, 0 (at 0, 0) where it does not
        project."""
        cam, stored = self.camera, self.stored_camera
        points = np.asarray(pose3d, np.float64)[HEATMAP_TO_POSE]
        raw_uv, uv = cam.project(points), stored.project(points)
        ok = np.isfinite(uv).all(1)
        in_circle = self.mask_radius <= 0 or np.hypot(*(np.nan_to_num(raw_uv) - [cam.cx, cam.cy]).T) <= self.mask_radius
        vis = np.where(ok, np.where(stored.in_image(np.nan_to_num(uv)) & in_circle, 2.0, 1.0), 0.0)
        return np.concatenate([np.where(ok[:, None], uv, 0.0), vis[:, None]], 1).astype(np.float32)

    def sample(self, key: str, image_path: Path, pose: np.ndarray, source: str, split: str, origin: str,
               **meta: Any) -> Sample | Skip:
        """One frame: `image_path` and its (15, 3) Mo2Cap2-order camera-frame pose in metres -> a Sample (pose3d
        (16, 3) by name, Head unknown in pose3d_mask), or the Skip of an unreadable / missing / wrong-size image.
        `meta`: make_meta's subject, sequence, frame, action, action_category and the source's extras."""
        image = self.image(image_path)
        if isinstance(image, Skip):
            return image
        pose3d, known = map_joints(pose, MO2CAP2_JOINTS, MO2CAP2_MAP, JOINTS)
        m = make_meta(source, split, self.stored_camera, kp2d_from_3d=True, **meta)
        return Sample(key=key, kp2d=self.kp2d(pose3d), meta=m, image=image, pose3d=pose3d, pose3d_mask=known,
                      image_format=self.image_format, origin=origin)
