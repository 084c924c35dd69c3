"""Heatmap codec: 2D joints <-> Gaussian heatmaps (numpy or torch, vectorised).

Grid convention (pixel-centre aligned, like cv2.resize): heatmap cell j covers image coordinate
(j + 0.5) * stride - 0.5, stride = image_size / heatmap_size (a float: 368 / 47 = 7.83).
Targets are unnormalised Gaussians (peak 1) around float centres; a joint that is unlabelled or whose
centre falls outside the grid gets an all-zero map and weight 0. Decoding takes the argmax and refines it
with a parabola through the log of 3 consecutive cells on each axis (exact for a Gaussian); on the
first / last cell of an axis (corners included) the 3-cell window is shifted inwards.
"""

from __future__ import annotations

import numpy as np
import torch

DEFAULT_SIGMA = 1.5  # heatmap pixels: ~12 px on a 368 image
TAIL = 1e-12  # 1D Gaussian values below this are set to 0


def image_to_heatmap(xy, image_size: int, heatmap_size: int):
    """(..., 2) image pixels -> heatmap pixels."""
    stride = image_size / heatmap_size
    return (xy + 0.5) / stride - 0.5


def heatmap_to_image(xy, image_size: int, heatmap_size: int):
    """(..., 2) heatmap pixels -> image pixels."""
    stride = image_size / heatmap_size
    return (xy + 0.5) * stride - 0.5


def encode(kp2d, image_size: int, heatmap_size: int, sigma=DEFAULT_SIGMA, out=None):
    """kp2d (..., K, 3) [x, y, v] in image pixels -> heatmaps (..., K, h, h) and weights (..., K).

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
    inside = ((centre >= -0.5) & (centre < heatmap_size - 0.5)).all(-1)
    labelled = (kp[..., 2] > 0) & inside
    weight = labelled.astype(np.float32) if xp is np else labelled.to(torch.float32)
    d = grid - centre[..., None]  # (..., K, 2, h): distances along x, then y
    g = xp.exp(d * d / (-2.0 * sig * sig))
    g[g < TAIL] = 0.0
    gy, gx = g[..., 1, :] * weight[..., None], g[..., 0, :]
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
