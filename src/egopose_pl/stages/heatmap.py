"""Stage 1 LightningModule: image -> heatmaps, masked heatmap MSE, PCK."""

from __future__ import annotations

import torch

from ..metrics import PCK
from ..models import HeatmapNetConfig
from ..models.losses import heatmap_mse
from .base import EgoPoseStage, OptimConfig, StageOutput


class HeatmapStage(EgoPoseStage):
    """batch["image"] (B, 3, S, S) -> StageOutput(heatmaps=(B, 15, h, h)), h = codec.heatmap_size.

    heatmap_net: the network's architecture; pretrained: None (Xavier init, the paper), "torchvision" or a
    local ResNet weights file for the backbone. Loss: heatmap_mse against batch["heatmaps"] weighted by
    batch["joint_weight"]. Logs val/pck, test/pck (PCK at pck_threshold x image_size px).
    """

    monitor = ("val/pck", "max")
    WEIGHT_SOURCES = ("pretrained",)

    def __init__(self, image_size: int = 368, heatmap_net: HeatmapNetConfig = HeatmapNetConfig(),
                 pretrained: str | None = None, pck_threshold: float = 0.1, optim: OptimConfig = OptimConfig()):
        super().__init__(image_size, optim)
        self.save_init_arguments()
        self.heatmap_net = heatmap_net.build(pretrained)
        self.val_pck = PCK(pck_threshold, image_size)
        self.test_pck = PCK(pck_threshold, image_size)

    def forward(self, batch: dict, reconstruct: bool = True) -> StageOutput:
        return StageOutput(heatmaps=self.heatmap_net(batch["image"]))

    def loss(self, batch: dict, out: StageOutput) -> tuple[torch.Tensor, dict]:
        return heatmap_mse(out.heatmaps, batch["heatmaps"], batch["joint_weight"]), {}

    def update_metrics(self, prefix: str, batch: dict, out: StageOutput) -> None:
        self._update_pck(getattr(self, f"{prefix}_pck"), out.heatmaps, batch)
