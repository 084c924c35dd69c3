"""Networks: stage-1 heatmap net, the lifters and their registry, losses.

A lifter maps (B, C, h, h) heatmaps to a (B, J, 3) pose and, when it has a second branch, a (B, C, h, h)
reconstruction: `forward(heatmaps, reconstruct=True) -> (pose, reconstruction or None)`, with an attribute
`heatmap_decoder` (None without a second branch). C = views x K: one camera's K = 15 maps (mono, views 1),
or the V views' maps stacked view by view (`stack_views`: a stereo rig's, with the pose in the device frame).
Adding a lifter = its class in models/ plus one entry in LIFTERS below (it is given `LifterConfig.channels`
input maps).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from ..errors import InputError
from ..skeleton import NUM_HEATMAP_JOINTS
from .baseline import CoordinateLifter
from .heatmap_net import HeatmapNet, HeatmapNetConfig
from .lifter import DualBranchLifter


@dataclass(frozen=True)
class LifterConfig:
    """Which lifter (a LIFTERS key) and its sizes: latent code z, encoder / heatmap-decoder hidden width,
    pose-decoder hidden width (the coordinate lifter uses none of them); views: the cameras whose heatmaps it
    reads together (1: mono, (B, K, h, h) in; 2: a stereo rig, (B, 2, K, h, h) stacked to (B, 2K, h, h)).
    A checkpoint records it, so a stereo lifter does not load where a mono one is asked for, nor the reverse."""

    kind: str = "dual"
    latent_dim: int = 20
    hidden: int = 512
    pose_hidden: int = 32
    views: int = 1

    @property
    def channels(self) -> int:
        """Input (and reconstructed) heatmap channels: views x K."""
        return self.views * NUM_HEATMAP_JOINTS

    def build(self, heatmap_size: int) -> nn.Module:
        if self.kind not in LIFTERS:
            raise ValueError(f"lifter kind must be one of {sorted(LIFTERS)}, got {self.kind!r}")
        check_view_count(self.views, "lifter")
        return LIFTERS[self.kind](heatmap_size, self)


def check_view_count(views: object, owner: str) -> int:
    """views, a positive int (cameras per sample) -> itself; else ValueError naming `owner`."""
    if isinstance(views, bool) or not isinstance(views, int) or views < 1:
        raise ValueError(f"{owner} views must be a positive integer, got {views!r}")
    return views


def check_views(x: torch.Tensor, views: int, name: str) -> torch.Tensor:
    """x, images or maps: (B, C, H, W) where views is 1 (mono), (B, V, C, H, W) with V == views otherwise ->
    x itself; else InputError naming `name` (what reads it), the layout wanted and the shape given."""
    if x.ndim == (4 if views == 1 else 5) and (views == 1 or x.shape[1] == views):
        return x
    want = "(B, C, H, W) (mono)" if views == 1 else f"(B, {views}, C, H, W) ({views} views)"
    got = {4: " (a mono batch)", 5: f" (a batch of {x.shape[1]} views)"}.get(x.ndim, "")
    raise InputError(f"{name}: expected {want}, got {tuple(x.shape)}{got}")


def stack_views(x: torch.Tensor, views: int) -> torch.Tensor:
    """Per-view maps or weights (B, V, K, ...) -> (B, V*K, ...), view v's joints at channels v*K .. v*K+K-1
    (the lifter's input layout); views == 1: a mono (B, K, ...) tensor, returned as is."""
    return x if views == 1 else x.flatten(1, 2)


def split_views(x: torch.Tensor, views: int) -> torch.Tensor:
    """The inverse of stack_views: (B, V*K, ...) -> (B, V, K, ...); views == 1: as is."""
    return x if views == 1 else x.unflatten(1, (views, -1))


def lift_views(lifter: nn.Module, maps: torch.Tensor, views: int,
               reconstruct: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
    """A lifter of `views` cameras on per-view maps (B, K, h, h) mono or (B, V, K, h, h): the pose (B, J, 3) and
    the reconstruction in the maps' layout (None when the lifter has no second branch or reconstruct is False)."""
    pose, recon = lifter(stack_views(maps, views), reconstruct=reconstruct)
    return pose, None if recon is None else split_views(recon, views)


LIFTERS: dict[str, Callable[[int, LifterConfig], nn.Module]] = {
    "dual": lambda size, c: DualBranchLifter(size, c.latent_dim, hidden=c.hidden, pose_hidden=c.pose_hidden,
                                             num_heatmap_joints=c.channels),
    "single": lambda size, c: DualBranchLifter(size, c.latent_dim, single_branch=True, hidden=c.hidden,
                                               pose_hidden=c.pose_hidden, num_heatmap_joints=c.channels),
    "coordinate": lambda size, c: CoordinateLifter(size, num_heatmap_joints=c.channels),
}

__all__ = ["HeatmapNet", "HeatmapNetConfig", "DualBranchLifter", "CoordinateLifter", "LifterConfig", "LIFTERS",
           "check_view_count", "check_views", "lift_views", "split_views", "stack_views"]
