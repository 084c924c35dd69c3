"""Stage 2 LightningModule: heatmaps -> 3D pose (+ heatmap reconstruction with the dual-branch lifter)."""

from __future__ import annotations

from typing import Literal

import torch

from ..checkpoints import load_stage
from ..metrics import PoseMetrics
from ..models import HeatmapNet
from ..models import heatmap_size as heatmap_size_for
from ..models.losses import lifting_loss
from .base import EgoPoseStage, LifterKind, make_lifter


class LiftingStage(EgoPoseStage):
    """Lifter input (B, 15, h, h) -> {"pose3d": (B, 16, 3) m Neck-relative, "input_heatmaps": the input,
    "reconstructed_heatmaps": (B, 15, h, h) when the lifter has a heatmap decoder and reconstruct=True}.

    input="pose_only": the lifter reads batch["input_heatmaps"] (heatmaps rendered from 2D labels with
    detector-like corruption); input="stage1": it reads the heatmaps a frozen HeatmapNet (loaded from
    `heatmap_checkpoint`, kept in eval mode, saved with this stage's weights) predicts from batch["image"].
    heatmap_backbone_depth / heatmap_head_channels: that network's architecture, read from
    heatmap_checkpoint (given ones must match it) and saved in this stage's hyper-parameters, so a saved
    checkpoint rebuilds without the stage-1 file (load_stage). Unused with input="pose_only".
    The reconstruction target is the lifter's input. Loss: models.losses.lifting_loss (paper lambdas).
    """

    monitor = ("val/mpjpe_mm", "min")
    FROM_STATE_DICT = ("heatmap_checkpoint",)

    def __init__(self, lifter: LifterKind = "dual", heatmap_size: int = 47, image_size: int = 368,
                 latent_dim: int = 20, hidden: int = 512, pose_hidden: int = 32,
                 input: Literal["pose_only", "stage1"] = "pose_only", heatmap_checkpoint: str | None = None,
                 heatmap_backbone_depth: Literal[18, 34, 50, 101] | None = None, heatmap_head_channels: int | None = None,
                 lambda_hm: float = 1e-3, lambda_p: float = 1e-1, lambda_theta: float = -1e-2,
                 lambda_L: float = 0.5, lr: float = 1e-3, weight_decay: float = 0.0,
                 scheduler: Literal["none", "step"] = "none", step_size: int = 1, gamma: float = 0.1):
        super().__init__(lr, weight_decay, scheduler, step_size, gamma)
        self.save_hyperparameters()
        if heatmap_size != heatmap_size_for(image_size):
            raise ValueError(f"heatmap_size {heatmap_size} does not match image_size {image_size} "
                             f"(expected {heatmap_size_for(image_size)})")
        self.input_mode = input
        self.lambdas = dict(lambda_hm=lambda_hm, lambda_p=lambda_p, lambda_theta=lambda_theta, lambda_L=lambda_L)
        self.lifter = make_lifter(lifter, heatmap_size, latent_dim, hidden, pose_hidden)
        self.frozen_heatmap_net = None
        if input == "stage1":
            self.frozen_heatmap_net = self._stage1_net(heatmap_checkpoint, heatmap_backbone_depth,
                                                       heatmap_head_channels).requires_grad_(False).eval()
        elif heatmap_checkpoint is not None:
            raise ValueError("heatmap_checkpoint is only used with input='stage1'")
        self.val_pose_metrics = PoseMetrics()
        self.test_pose_metrics = PoseMetrics(pa=True)

    def _stage1_net(self, checkpoint: str | None, depth: int | None, head_channels: int | None) -> HeatmapNet:
        """The frozen HeatmapNet: from `checkpoint` (its architecture recorded in self.hparams), or built
        from the recorded architecture (a saved LiftingStage; its state_dict holds the weights)."""
        if checkpoint is None:
            if depth is None or head_channels is None:
                raise ValueError("LiftingStage(input='stage1') needs heatmap_checkpoint (a HeatmapStage checkpoint), "
                                 "or heatmap_backbone_depth and heatmap_head_channels when a saved LiftingStage "
                                 "holds the weights")
            return HeatmapNet(depth, head_channels=head_channels)
        from .heatmap import HeatmapStage

        stage1 = load_stage(checkpoint, HeatmapStage)
        if stage1.heatmap_size != self.hparams.heatmap_size:
            raise ValueError(f"{checkpoint}: HeatmapStage outputs {stage1.heatmap_size}px heatmaps, "
                             f"this LiftingStage expects heatmap_size {self.hparams.heatmap_size}")
        for name, given in (("backbone_depth", depth), ("head_channels", head_channels)):
            if given is not None and given != stage1.hparams[name]:
                raise ValueError(f"{checkpoint}: {name} is {stage1.hparams[name]}, heatmap_{name} says {given}")
            self.hparams[f"heatmap_{name}"] = stage1.hparams[name]
        return stage1.net

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen_heatmap_net is not None:
            self.frozen_heatmap_net.eval()
        return self

    def lifter_input(self, batch: dict) -> torch.Tensor:
        """(B, 15, h, h): batch["input_heatmaps"] (pose_only) or the frozen net's output on batch["image"]."""
        if self.frozen_heatmap_net is not None:
            with torch.no_grad():
                return self.frozen_heatmap_net(batch["image"])
        if "input_heatmaps" not in batch:
            raise KeyError("LiftingStage(input='pose_only') needs batch['input_heatmaps'] (keys: "
                           f"{sorted(batch)})")
        return batch["input_heatmaps"]

    def forward(self, batch: dict, reconstruct: bool = True) -> dict[str, torch.Tensor]:
        x = self.lifter_input(batch)
        pose, recon = self.lifter(x, reconstruct=reconstruct)
        out = {"pose3d": pose, "input_heatmaps": x}
        if recon is not None:
            out["reconstructed_heatmaps"] = recon
        return out

    def loss(self, batch: dict, out: dict) -> tuple[torch.Tensor, dict]:
        return lifting_loss(out["pose3d"], batch["pose3d"], batch["pose3d_mask"], batch["has_3d"],
                            out.get("reconstructed_heatmaps"), out["input_heatmaps"], **self.lambdas)

    def update_metrics(self, prefix: str, batch: dict, out: dict) -> None:
        self._update_pose(getattr(self, f"{prefix}_pose_metrics"), out["pose3d"], batch)
