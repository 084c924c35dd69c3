"""Image helpers shared by the data recipes and `egopose infer`: reading an image file to RGB, square
crop + resize.

Pixel convention: pixel centres at integer coordinates (as in camera.py). A crop box is (x0, y0, side)
in source pixels: image[y0:y0+side, x0:x0+side], padded with black where it leaves the image.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .data.sample import decode_image


def read_image(path: str | Path) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB of a JPEG/PNG (alpha dropped, 16-bit scaled to 8), None when the file is
    missing, unreadable or does not decode."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    return decode_image(data) if data else None


def box_affine(x0: int, y0: int, side: int, size: int) -> np.ndarray:
    """(2, 3) source -> stored pixel affine of the square crop (x0, y0, side) resized to size x size
    (pixel-centre aligned like cv2.resize and Camera.resize)."""
    s = size / side
    return np.array([[s, 0.0, s * (0.5 - x0) - 0.5], [0.0, s, s * (0.5 - y0) - 0.5]])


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
