"""Networks: stage-1 heatmap net, dual/single-branch lifter, Martinez-style coordinate lifter, losses."""

from .baseline import CoordinateLifter
from .heatmap_net import HeatmapNet, heatmap_size
from .lifter import DualBranchLifter

__all__ = ["HeatmapNet", "heatmap_size", "DualBranchLifter", "CoordinateLifter"]
