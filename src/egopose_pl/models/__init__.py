"""Networks: stage-1 heatmap net, the lifters and their registry, losses.

A lifter maps (B, K, h, h) heatmaps to a (B, J, 3) pose and, when it has a second branch, a (B, K, h, h)
reconstruction: `forward(heatmaps, reconstruct=True) -> (pose, reconstruction or None)`, with an attribute
`heatmap_decoder` (None without a second branch). Adding a lifter = its class in models/ plus one entry
in LIFTERS below.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from torch import nn

from .baseline import CoordinateLifter
from .heatmap_net import HeatmapNet, HeatmapNetConfig
from .lifter import DualBranchLifter


@dataclass(frozen=True)
class LifterConfig:
    """Which lifter (a LIFTERS key) and its sizes: latent code z, encoder / heatmap-decoder hidden width,
    pose-decoder hidden width (the coordinate lifter uses none of them)."""

    kind: str = "dual"
    latent_dim: int = 20
    hidden: int = 512
    pose_hidden: int = 32

    def build(self, heatmap_size: int) -> nn.Module:
        if self.kind not in LIFTERS:
            raise ValueError(f"lifter kind must be one of {sorted(LIFTERS)}, got {self.kind!r}")
        return LIFTERS[self.kind](heatmap_size, self)


LIFTERS: dict[str, Callable[[int, LifterConfig], nn.Module]] = {
    "dual": lambda size, c: DualBranchLifter(size, c.latent_dim, hidden=c.hidden, pose_hidden=c.pose_hidden),
    "single": lambda size, c: DualBranchLifter(size, c.latent_dim, single_branch=True, hidden=c.hidden,
                                               pose_hidden=c.pose_hidden),
    "coordinate": lambda size, c: CoordinateLifter(size),
}

__all__ = ["HeatmapNet", "HeatmapNetConfig", "DualBranchLifter", "CoordinateLifter", "LifterConfig", "LIFTERS"]
