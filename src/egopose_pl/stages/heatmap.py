"""Stage 1 LightningModule: image -> heatmaps, masked heatmap MSE, PCK."""

from __future__ import annotations

from typing import Literal

import torch

from ..metrics import PCK
from ..models import HeatmapNet, heatmap_size
from ..models.losses import heatmap_mse
from .base import EgoPoseStage


class HeatmapStage(EgoPoseStage):
    """batch["image"] (B, 3, S, S) -> {"heatmaps": (B, 15, h, h)}, h = 4 * ceil(S / 32) - 1.

    Loss: heatmap_mse against batch["heatmaps"] weighted by batch["joint_weight"]. Logs val/pck, test/pck
    (PCK at pck_threshold x image_size px).
    """

    monitor = ("val/pck", "max")
    FROM_STATE_DICT = ("pretrained",)

    def __init__(self, backbone_depth: Literal[18, 34, 50, 101] = 101, pretrained: str | None = None,
                 image_size: int = 368, head_channels: int = 256, pck_threshold: float = 0.1,
                 lr: float = 1e-3, weight_decay: float = 0.0, scheduler: Literal["none", "step"] = "none",
                 step_size: int = 1, gamma: float = 0.1):
        super().__init__(lr, weight_decay, scheduler, step_size, gamma)
        self.save_hyperparameters()
        self.image_size = image_size
        self.heatmap_size = heatmap_size(image_size)
        self.net = HeatmapNet(backbone_depth, pretrained=pretrained, head_channels=head_channels)
        self.val_pck = PCK(pck_threshold, image_size)
        self.test_pck = PCK(pck_threshold, image_size)

    def forward(self, batch: dict, reconstruct: bool = True) -> dict[str, torch.Tensor]:
        return {"heatmaps": self.net(batch["image"])}

    def loss(self, batch: dict, out: dict) -> tuple[torch.Tensor, dict]:
        return heatmap_mse(out["heatmaps"], batch["heatmaps"], batch["joint_weight"]), {}

    def update_metrics(self, prefix: str, batch: dict, out: dict) -> None:
        self._update_pck(getattr(self, f"{prefix}_pck"), out["heatmaps"], batch, self.image_size)
