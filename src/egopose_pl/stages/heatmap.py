"""Stage 1 LightningModule: image -> heatmaps, masked heatmap MSE, PCK."""

from __future__ import annotations

import torch

from ..models import HeatmapNetConfig, stack_views
from ..models.losses import heatmap_mse
from .base import EgoPoseStage, OptimConfig, StageOutput


class HeatmapStage(EgoPoseStage):
    """batch["image"] (B, 3, S, S) -> StageOutput(heatmaps=(B, 15, h, h)), h = codec.heatmap_size.

    heatmap_net: the network's architecture; pretrained: None (Xavier init, the paper), "torchvision" or a
    local ResNet weights file for the backbone. Loss: heatmap_mse against batch["heatmaps"] weighted by
    batch["joint_weight"]. Logs val/pck, test/pck (PCK at pck_threshold x image_size px).

    views: 1 (mono), or V > 1 for batches of V cameras (image (B, V, 3, S, S) -> heatmaps (B, V, 15, h, h)): the
    one network runs on every view (shared weights), the loss and val/pck average over all views' joints,
    val/pck_view<v> per view. Its heatmap_net serves mono and stereo lifters alike.
    """

    monitor = ("val/pck", "max")
    WEIGHT_SOURCES = ("pretrained",)

    def __init__(self, image_size: int = 368, heatmap_net: HeatmapNetConfig = HeatmapNetConfig(),
                 pretrained: str | None = None, pck_threshold: float = 0.1, optim: OptimConfig = OptimConfig(),
                 views: int = 1):
        super().__init__(image_size, optim, views)
        self.save_init_arguments()
        self.heatmap_net = heatmap_net.build(pretrained)
        self.add_pck(pck_threshold)

    def forward(self, batch: dict, reconstruct: bool = True) -> StageOutput:
        return StageOutput(heatmaps=self.heatmap_net(self.view_input(batch, "image")))

    def loss(self, batch: dict, out: StageOutput) -> tuple[torch.Tensor, dict]:
        return heatmap_mse(*(stack_views(x, self.views) for x in (out.heatmaps, batch["heatmaps"],
                                                                  batch["joint_weight"]))), {}

    def update_metrics(self, prefix: str, batch: dict, out: StageOutput) -> None:
        self._update_pck(prefix, out.heatmaps, batch)
