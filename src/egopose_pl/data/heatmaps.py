"""Heatmap codec: 2D joints <-> Gaussian heatmaps (numpy or torch, vectorised).

Grid convention (pixel-centre aligned, like cv2.resize): heatmap cell j covers image coordinate
(j + 0.5) * stride - 0.5, stride = image_size / heatmap_size (a float: 368 / 47 = 7.83).
Targets are unnormalised Gaussians (peak 1) around float centres; a joint that is unlabelled or whose
centre falls outside the grid gets an all-zero map and weight 0. Decoding takes the argmax and refines it
with a parabola through the log of the 3 neighbours on each axis (exact for a Gaussian); on the
border cells, with the Gaussian through the one inner neighbour and the other axis' width (the four
corner cells keep the integer argmax).
"""

from __future__ import annotations

import numpy as np
import torch

DEFAULT_SIGMA = 1.5  # heatmap pixels: ~12 px on a 368 image


def image_to_heatmap(xy, image_size: int, heatmap_size: int):
    """(..., 2) image pixels -> heatmap pixels."""
    stride = image_size / heatmap_size
    return (xy + 0.5) / stride - 0.5


def heatmap_to_image(xy, image_size: int, heatmap_size: int):
    """(..., 2) heatmap pixels -> image pixels."""
    stride = image_size / heatmap_size
    return (xy + 0.5) * stride - 0.5


def encode(kp2d, image_size: int, heatmap_size: int, sigma=DEFAULT_SIGMA):
    """kp2d (..., K, 3) [x, y, v] in image pixels -> heatmaps (..., K, h, h) and weights (..., K).

    numpy in, numpy out; torch in, torch out. `sigma` is a float or a (..., K) array (heatmap pixels).
    """
    is_np = isinstance(kp2d, np.ndarray)
    kp = torch.as_tensor(kp2d, dtype=torch.float32)
    centre = image_to_heatmap(kp[..., :2], image_size, heatmap_size)
    inside = ((centre >= -0.5) & (centre < heatmap_size - 0.5)).all(-1)
    weight = ((kp[..., 2] > 0) & inside).to(torch.float32)
    grid = torch.arange(heatmap_size, dtype=torch.float32, device=kp.device)
    sig = torch.as_tensor(sigma, dtype=torch.float32, device=kp.device)
    sig = sig.expand(kp.shape[:-1])[..., None]
    gx = torch.exp(-((grid - centre[..., 0:1]) ** 2) / (2 * sig**2))  # (..., K, w)
    gy = torch.exp(-((grid - centre[..., 1:2]) ** 2) / (2 * sig**2))  # (..., K, h)
    heatmaps = gy[..., :, None] * gx[..., None, :] * weight[..., None, None]
    return (heatmaps.numpy(), weight.numpy()) if is_np else (heatmaps, weight)


def decode(heatmaps):
    """heatmaps (..., K, h, w) -> coordinates (..., K, 2) in heatmap pixels and peak values (..., K).

    numpy in, numpy out; torch in, torch out (not differentiable through the argmax).
    """
    is_np = isinstance(heatmaps, np.ndarray)
    hm = torch.as_tensor(heatmaps, dtype=torch.float32)
    h, w = hm.shape[-2:]
    flat = hm.flatten(-2)
    peak, idx = flat.max(-1)
    y, x = idx // w, idx % w
    log = torch.log(hm.clamp_min(1e-10)).flatten(-2)

    def at(yy, xx):
        return log.gather(-1, (yy * w + xx)[..., None]).squeeze(-1)

    def axis(pos, size, before, after):
        """Sub-pixel offset along one axis and the log-curvature (-1 / sigma^2) seen there."""
        a, b, c = at(*before), centre, at(*after)
        denom = a - 2 * b + c
        ok = (pos > 0) & (pos < size - 1) & (denom < -1e-6)
        d = 0.5 * (a - c) / torch.where(ok, denom, torch.full_like(denom, -1.0))
        return torch.where(ok, d, torch.zeros_like(d)), torch.where(ok, denom, torch.full_like(denom, float("nan")))

    def border(pos, size, offset, before, after, curvature):
        """At the first / last cell, fit the Gaussian through one neighbour using the other axis' sigma."""
        sigma2 = -1.0 / curvature
        first = sigma2 * (at(*after) - centre) + 0.5
        last = sigma2 * (centre - at(*before)) - 0.5
        d = torch.where(pos == 0, first, torch.where(pos == size - 1, last, offset))
        use = torch.isfinite(d) & ((pos == 0) | (pos == size - 1))
        return torch.where(use, d, offset)

    xl, xr = (x - 1).clamp(0, w - 1), (x + 1).clamp(0, w - 1)
    yu, yd = (y - 1).clamp(0, h - 1), (y + 1).clamp(0, h - 1)
    centre = at(y, x)
    dx, cx = axis(x, w, (y, xl), (y, xr))
    dy, cy = axis(y, h, (yu, x), (yd, x))
    dx = border(x, w, dx, (y, xl), (y, xr), cy)
    dy = border(y, h, dy, (yu, x), (yd, x), cx)
    dx, dy = dx.clamp(-1, 1), dy.clamp(-1, 1)
    coords = torch.stack([x + dx, y + dy], -1).to(torch.float32)
    return (coords.numpy(), peak.numpy()) if is_np else (coords, peak)
