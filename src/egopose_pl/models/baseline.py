"""The paper's comparison lifter (Martinez et al. 2017): 2D joint coordinates -> residual MLP -> 3D pose."""

from __future__ import annotations

import torch
from torch import nn

from ..data.heatmaps import decode
from ..skeleton import NUM_HEATMAP_JOINTS, NUM_JOINTS
from .heatmap_net import xavier_init

POSE_SCALE_M = 0.1  # the MLP predicts decimetres, see CoordinateLifter


class _Block(nn.Module):
    """Two (Linear -> BN -> ReLU -> Dropout) layers with a residual connection."""

    def __init__(self, width: int, dropout: float):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Linear(width, width), nn.BatchNorm1d(width), nn.ReLU(inplace=True), nn.Dropout(dropout),
            nn.Linear(width, width), nn.BatchNorm1d(width), nn.ReLU(inplace=True), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.layers(x)


class CoordinateLifter(nn.Module):
    """(B, C, h, h) heatmaps -> sub-pixel argmax coordinates in [-1, 1] -> (B, J, 3) pose (metres).

    C = num_heatmap_joints: K, or V x K for V views stacked (models.stack_views), read as V x K 2D joints.

    The argmax is not differentiable: trained end to end, no gradient reaches the heatmap net from 3D.
    Same call signature as DualBranchLifter; it never reconstructs heatmaps. The MLP's output is in units of
    POSE_SCALE_M, as Martinez et al. standardise their targets: in metres the xavier-initialised network with
    dropout 0.5 starts at outputs of std ~2.8 m, far from body scale, and trains far slower (results/table2.md).
    """

    def __init__(self, heatmap_size: int = 47, width: int = 1024, blocks: int = 2, dropout: float = 0.5,
                 num_heatmap_joints: int = NUM_HEATMAP_JOINTS, num_joints: int = NUM_JOINTS):
        super().__init__()
        self.heatmap_size, self.num_joints = heatmap_size, num_joints
        self.heatmap_decoder = None
        self.net = nn.Sequential(
            nn.Linear(num_heatmap_joints * 2, width), nn.BatchNorm1d(width), nn.ReLU(inplace=True),
            nn.Dropout(dropout), *[_Block(width, dropout) for _ in range(blocks)],
            nn.Linear(width, num_joints * 3))
        xavier_init(self)

    def coordinates(self, heatmaps: torch.Tensor) -> torch.Tensor:
        """(B, C, h, h) -> (B, 2C) joint coordinates normalised to [-1, 1] over the grid."""
        coords, _ = decode(heatmaps.detach())
        return (coords / (self.heatmap_size - 1) * 2 - 1).flatten(1)

    def forward(self, heatmaps: torch.Tensor, reconstruct: bool = True) -> tuple[torch.Tensor, None]:
        return (self.net(self.coordinates(heatmaps)) * POSE_SCALE_M).view(-1, self.num_joints, 3), None
