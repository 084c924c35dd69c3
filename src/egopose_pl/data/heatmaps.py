"""Heatmap codec: 2D joints <-> Gaussian heatmaps (numpy or torch, vectorised).

`HeatmapCodec(image_size, sigma)` owns the three sizes (model input side S, heatmap side h, Gaussian sigma)
and is the one place that derives h from S: h = 4 * ceil(S / 32) - 1, the output side of the stage-1
network (a stride-32 ResNet, then ConvT(k3, s2, p1): n -> 2n - 1 and ConvT(k3, s2, p0): n -> 2n + 1),
so 368 -> 47, 256 -> 31, 128 -> 15, 64 -> 7. The module-level functions take the sizes explicitly.

Grid convention (pixel-centre aligned, like cv2.resize): heatmap cell j covers image coordinate
(j + 0.5) * stride - 0.5, stride = image_size / heatmap_size (a float: 368 / 47 = 7.83).
Targets are unnormalised Gaussians (peak 1) around float centres. A labelled joint (visibility > 0) has
weight 1; when its centre falls outside the grid (a hand out of view) its target is the all-zero map, so
the network learns an empty map there. An unlabelled joint (visibility 0) has an all-zero map and weight 0.
Decoding takes the argmax and refines it with a parabola through the log of 3 consecutive cells on each
axis (exact for a Gaussian); on the first / last cell of an axis (corners included) the 3-cell window is
shifted inwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

DEFAULT_SIGMA = 1.5  # heatmap pixels: ~12 px on a 368 image
TAIL = 1e-12  # 1D Gaussian values below this are set to 0


def heatmap_size_for(image_size: int) -> int:
    """Heatmap side h for an S-pixel square model input: 4 * ceil(S / 32) - 1 (module docstring)."""
    if image_size < 1:
        raise ValueError(f"image_size must be positive, got {image_size}")
    return 4 * math.ceil(image_size / 32) - 1


def image_to_heatmap(xy, image_size: int, heatmap_size: int):
    """(..., 2) image pixels -> heatmap pixels."""
    stride = image_size / heatmap_size
    return (xy + 0.5) / stride - 0.5


def heatmap_to_image(xy, image_size: int, heatmap_size: int):
    """(..., 2) heatmap pixels -> image pixels."""
    stride = image_size / heatmap_size
    return (xy + 0.5) * stride - 0.5


def grid_affine(heatmap_size: int, width: int, height: int) -> np.ndarray:
    """(3, 3) affine taking heatmap cells (x, y) of an h x h grid over a width x height image to image pixels:
    (j + 0.5) * width / h - 0.5 on x, the same with height on y (heatmap_to_image per axis)."""
    sx, sy = width / heatmap_size, height / heatmap_size
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def on_grid(centre, heatmap_size: int):
    """(..., 2) heatmap pixels -> (...,) bool: inside the h x h grid (cell centres -0.5 .. h - 0.5)."""
    return ((centre >= -0.5) & (centre < heatmap_size - 0.5)).all(-1)


def encode(kp2d, image_size: int, heatmap_size: int, sigma=DEFAULT_SIGMA, out=None):
    """kp2d (..., K, 3) [x, y, v] in image pixels -> heatmaps (..., K, h, h) and weights (..., K) = v > 0.

    numpy in, numpy out (computed in numpy: cheap in data workers); torch in, torch out (on kp2d's
    device). `sigma` is a float or a (..., K) array (heatmap pixels). Each map is the outer product of
    a 1D Gaussian in y (times the weight) and one in x; 1D values below TAIL (beyond 7.4 sigma) are 0,
    which keeps the products out of denormal floats (4x slower arithmetic). `out`: a numpy float32
    array of the heatmaps' shape to write them into (numpy input only).
    """
    if isinstance(kp2d, np.ndarray):
        xp, kp = np, kp2d.astype(np.float32, copy=False)
        grid = np.arange(heatmap_size, dtype=np.float32)
        sig = sigma if np.isscalar(sigma) else np.asarray(sigma, np.float32)[..., None, None]
    else:
        xp, kp = torch, torch.as_tensor(kp2d, dtype=torch.float32)
        grid = torch.arange(heatmap_size, dtype=torch.float32, device=kp.device)
        sig = sigma if isinstance(sigma, (int, float)) else \
            torch.as_tensor(sigma, dtype=torch.float32, device=kp.device)[..., None, None]
    centre = image_to_heatmap(kp[..., :2], image_size, heatmap_size)  # (..., K, 2)
    labelled = kp[..., 2] > 0
    drawn = labelled & on_grid(centre, heatmap_size)
    if xp is np:
        weight, drawn = labelled.astype(np.float32), drawn.astype(np.float32)
    else:
        weight, drawn = labelled.to(torch.float32), drawn.to(torch.float32)
    d = grid - centre[..., None]  # (..., K, 2, h): distances along x, then y
    g = xp.exp(d * d / (-2.0 * sig * sig))
    g[g < TAIL] = 0.0
    gy, gx = g[..., 1, :] * drawn[..., None], g[..., 0, :]
    if xp is np:
        return np.einsum("...ki,...kj->...kij", gy, gx, out=out), weight
    return torch.einsum("...ki,...kj->...kij", gy, gx), weight


def decode(heatmaps):
    """heatmaps (..., K, h, w) -> coordinates (..., K, 2) in heatmap pixels and peak values (..., K).

    numpy in, numpy out; torch in, torch out (not differentiable through the argmax). Needs h, w >= 3.
    """
    is_np = isinstance(heatmaps, np.ndarray)
    hm = torch.as_tensor(heatmaps, dtype=torch.float32)
    h, w = hm.shape[-2:]
    if h < 3 or w < 3:
        raise ValueError(f"heatmaps must be at least 3x3, got {h}x{w}")
    flat = hm.flatten(-2)
    peak, idx = flat.max(-1)
    y, x = idx // w, idx % w
    log = torch.log(hm.clamp_min(1e-10)).flatten(-2)

    def at(yy, xx):
        return log.gather(-1, (yy * w + xx)[..., None]).squeeze(-1)

    def refine(pos, size, sample):
        """Vertex of the parabola through the log at 3 consecutive cells around `pos` along one axis
        (the window shifted inwards on the first / last cell), as an offset from `pos` in [-1, 1]."""
        mid = pos.clamp(1, size - 2)
        a, b, c = sample(mid - 1), sample(mid), sample(mid + 1)
        denom = a - 2 * b + c
        ok = denom < -1e-6
        vertex = mid + 0.5 * (a - c) / torch.where(ok, denom, torch.full_like(denom, -1.0))
        return torch.where(ok, vertex - pos, torch.zeros_like(denom)).clamp(-1, 1)

    dx = refine(x, w, lambda xx: at(y, xx))
    dy = refine(y, h, lambda yy: at(yy, x))
    coords = torch.stack([x + dx, y + dy], -1).to(torch.float32)
    return (coords.numpy(), peak.numpy()) if is_np else (coords, peak)


@dataclass(frozen=True)
class HeatmapCodec:
    """2D joints in model-input pixels <-> heatmaps, for one model input size.

    image_size: model input side S (px); sigma: Gaussian sigma in heatmap pixels. heatmap_size (h) is
    derived from S (heatmap_size_for). Picklable (it travels to DataLoader workers).
    """

    image_size: int
    sigma: float = DEFAULT_SIGMA

    @property
    def heatmap_size(self) -> int:
        return heatmap_size_for(self.image_size)

    @property
    def stride(self) -> float:
        """Image pixels per heatmap cell (a float: 368 / 47 = 7.83)."""
        return self.image_size / self.heatmap_size

    def to_heatmap(self, xy):
        """(..., 2) model-input pixels -> heatmap pixels."""
        return image_to_heatmap(xy, self.image_size, self.heatmap_size)

    def to_image(self, xy):
        """(..., 2) heatmap pixels -> model-input pixels."""
        return heatmap_to_image(xy, self.image_size, self.heatmap_size)

    def in_view(self, kp2d):
        """(..., K, >=2) model-input pixels -> (..., K) bool: the point lies on the heatmap grid (the image)."""
        return on_grid(self.to_heatmap(kp2d[..., :2]), self.heatmap_size)

    def encode(self, kp2d, sigma=None, out=None):
        """kp2d (..., K, 3) model-input px -> heatmaps (..., K, h, h) and weights (..., K); see `encode`.
        sigma: None (the codec's), a float or a (..., K) array of heatmap pixels."""
        return encode(kp2d, self.image_size, self.heatmap_size, self.sigma if sigma is None else sigma, out=out)

    def decode(self, heatmaps):
        """heatmaps (..., K, h, h) -> coordinates (..., K, 2) in model-input pixels and peaks (..., K)."""
        if heatmaps.shape[-1] != self.heatmap_size or heatmaps.shape[-2] != self.heatmap_size:
            raise ValueError(f"heatmaps are {tuple(heatmaps.shape[-2:])}, a {self.image_size}px input has "
                             f"{self.heatmap_size}x{self.heatmap_size}")
        coords, peak = decode(heatmaps)
        return self.to_image(coords), peak
