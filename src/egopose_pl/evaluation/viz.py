"""Drawing: 2D skeletons on images, heatmap grids, orthographic 3D skeleton views, tiling.

Everything returns uint8 RGB arrays (H, W, 3) made with cv2 / numpy (no display, no matplotlib state).
Colours: ground truth green, prediction red.
"""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from ..data.batch import IMAGENET_MEAN, IMAGENET_STD
from ..skeleton import BONES, HEATMAP_BONES, HEATMAP_JOINTS

GT_COLOR = (40, 200, 60)
PRED_COLOR = (230, 40, 40)


def to_uint8_image(image) -> np.ndarray:
    """A model-input image (3, H, W) float normalised with IMAGENET mean/std (torch or numpy), a (3, H, W)
    uint8 loader image, or an (H, W, 3) uint8 image -> (H, W, 3) uint8 RGB."""
    a = image.detach().cpu().numpy() if hasattr(image, "detach") else np.asarray(image)
    if a.dtype == np.uint8:  # (H, W, 3), or (3, H, W) as the loaders deliver batch["image"]
        return np.ascontiguousarray(a.transpose(1, 2, 0) if a.ndim == 3 and a.shape[0] == 3 != a.shape[2] else a)
    if a.ndim != 3 or a.shape[0] != 3:
        raise ValueError(f"expected a (3, H, W) normalised image, got shape {a.shape}")
    rgb = a.transpose(1, 2, 0) * np.asarray(IMAGENET_STD) + np.asarray(IMAGENET_MEAN)
    return np.ascontiguousarray(np.clip(rgb * 255 + 0.5, 0, 255).astype(np.uint8))


def label(image: np.ndarray, text: str, scale: float = 0.4) -> np.ndarray:
    """Copy of `image` with `text` written in the top-left corner (white on a dark box)."""
    out = np.ascontiguousarray(image).copy()
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(out, (0, 0), (w + 4, h + base + 4), (0, 0, 0), -1)
    cv2.putText(out, text, (2, h + 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def draw_skeleton_2d(image: np.ndarray, kp2d, color=GT_COLOR, bones=HEATMAP_BONES, thickness: int = 2) -> np.ndarray:
    """Draw joints and bones on a copy of `image` (H, W, 3) uint8.

    kp2d: (K, 2) or (K, 3) pixels (+ visibility: joints with visibility 0 and their bones are skipped).
    Non-finite points are skipped.
    """
    out = np.ascontiguousarray(image).copy()
    kp = np.asarray(kp2d, np.float64)
    ok = np.isfinite(kp[:, :2]).all(1) & ((kp[:, 2] > 0) if kp.shape[1] > 2 else True)
    pts = np.where(ok[:, None], kp[:, :2], 0).round().astype(np.int64)
    for a, b in bones:
        if ok[a] and ok[b]:
            cv2.line(out, tuple(map(int, pts[a])), tuple(map(int, pts[b])), color, thickness, cv2.LINE_AA)
    for i in np.flatnonzero(ok):
        cv2.circle(out, tuple(map(int, pts[i])), thickness + 1, color, -1, cv2.LINE_AA)
    return out


def heatmap_grid(heatmaps, cols: int = 5, cell: int = 64, names: Sequence[str] | None = HEATMAP_JOINTS,
                 vmax: float | None = 1.0) -> np.ndarray:
    """(K, h, w) heatmaps -> one RGB image: a cols-wide grid of cell x cell JET-coloured maps.

    Values are clipped to [0, vmax] (vmax None: each map scaled by its own maximum).
    """
    hm = heatmaps.detach().float().cpu().numpy() if hasattr(heatmaps, "detach") else np.asarray(heatmaps, np.float32)
    if hm.ndim != 3:
        raise ValueError(f"expected (K, h, w) heatmaps, got shape {hm.shape}")
    k = hm.shape[0]
    rows = -(-k // cols)
    grid = np.zeros((rows * cell, cols * cell, 3), np.uint8)
    for i in range(k):
        top = vmax if vmax is not None else max(float(hm[i].max()), 1e-6)
        gray = np.clip(hm[i] / top, 0, 1)
        gray = cv2.resize((gray * 255).astype(np.uint8), (cell, cell), interpolation=cv2.INTER_NEAREST)
        tile = cv2.cvtColor(cv2.applyColorMap(gray, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
        if names is not None and i < len(names):
            cv2.putText(tile, names[i][:10], (2, 10), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (255, 255, 255), 1, cv2.LINE_AA)
        r, c = divmod(i, cols)
        grid[r * cell:(r + 1) * cell, c * cell:(c + 1) * cell] = tile
    return grid


# Orthographic views of the OpenCV camera frame (x right, y down, z forward): (horizontal, vertical) axes.
# panel label -> (horizontal, vertical) camera-frame axes; the camera looks down the body along z
VIEWS = {"camera view (x, y)": (0, 1), "side (z, y)": (2, 1), "top (x, z)": (0, 2)}


def pose3d_image(poses: Sequence, colors: Sequence = (GT_COLOR, PRED_COLOR), size: int = 224,
                 extent_m: float = 2.4, views: Sequence[str] = tuple(VIEWS),
                 cols: int | None = None) -> np.ndarray:
    """Orthographic drawings of 3D skeletons from fixed viewpoints, one panel per view, side by side.

    poses: sequence of (J, 3) camera-frame poses in metres (e.g. [gt, pred]; None entries skipped);
    every panel spans `extent_m` metres centred on the first pose's bounding-box centre, so poses are
    comparable across panels and figures. Views: VIEWS.
    cols: panels per row (default: all in one row).
    """
    poses = [None if p is None else np.asarray(p.detach().cpu() if hasattr(p, "detach") else p, np.float64)
             for p in poses]
    ref = next((p for p in poses if p is not None), None)
    if ref is None:
        raise ValueError("pose3d_image needs at least one pose")
    centre = (np.nanmin(ref, 0) + np.nanmax(ref, 0)) / 2
    px_per_m = size / extent_m
    panels = []
    for view in views:
        h_ax, v_ax = VIEWS[view]
        panel = np.full((size, size, 3), 255, np.uint8)
        cv2.line(panel, (size // 2, 0), (size // 2, size), (225, 225, 225), 1)
        cv2.line(panel, (0, size // 2), (size, size // 2), (225, 225, 225), 1)
        for pose, color in zip(poses, colors):
            if pose is None:
                continue
            uv = np.stack([(pose[:, h_ax] - centre[h_ax]) * px_per_m + size / 2,
                           (pose[:, v_ax] - centre[v_ax]) * px_per_m + size / 2], 1)
            panel = draw_skeleton_2d(panel, uv, color, bones=BONES, thickness=1)
        panels.append(label(panel, view))
    return np.concatenate(panels, 1) if cols is None else tile(panels, cols, pad=0)


def tile(images: Sequence[np.ndarray], cols: int | None = None, pad: int = 2) -> np.ndarray:
    """Tile RGB images row-major into one image (cells sized to the largest, white padding)."""
    if not images:
        raise ValueError("nothing to tile")
    cols = cols or len(images)
    h = max(i.shape[0] for i in images)
    w = max(i.shape[1] for i in images)
    rows = -(-len(images) // cols)
    out = np.full((rows * (h + pad) - pad, cols * (w + pad) - pad, 3), 255, np.uint8)
    for n, img in enumerate(images):
        r, c = divmod(n, cols)
        out[r * (h + pad):r * (h + pad) + img.shape[0], c * (w + pad):c * (w + pad) + img.shape[1]] = img
    return out


def hconcat(images: Sequence[np.ndarray], pad: int = 2) -> np.ndarray:
    """Images side by side at their own widths (top-aligned, white padding)."""
    h = max(i.shape[0] for i in images)
    out = np.full((h, sum(i.shape[1] for i in images) + pad * (len(images) - 1), 3), 255, np.uint8)
    x = 0
    for img in images:
        out[:img.shape[0], x:x + img.shape[1]] = img
        x += img.shape[1] + pad
    return out


def fit_height(image: np.ndarray, height: int) -> np.ndarray:
    """Resize keeping the aspect ratio so the image is `height` pixels tall."""
    w = max(1, round(image.shape[1] * height / image.shape[0]))
    return cv2.resize(image, (w, height), interpolation=cv2.INTER_AREA if image.shape[0] > height else cv2.INTER_LINEAR)


def save_png(path, image: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG (parent folders created); raises OSError when cv2 cannot write."""
    from pathlib import Path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
