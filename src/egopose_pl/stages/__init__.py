"""The three LightningModules: HeatmapStage (stage 1), LiftingStage (stage 2), EndToEnd (joint fine-tuning)."""

from .base import EgoPoseStage
from .end_to_end import EndToEnd
from .heatmap import HeatmapStage
from .lifting import LiftingStage

__all__ = ["EgoPoseStage", "HeatmapStage", "LiftingStage", "EndToEnd"]
