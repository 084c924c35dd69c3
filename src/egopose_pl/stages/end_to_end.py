"""End-to-end LightningModule: image -> HeatmapNet -> lifter, initialised from the two stage checkpoints."""

from __future__ import annotations

from typing import Literal

import torch

from ..checkpoints import load_stage
from ..metrics import PCK, PoseMetrics
from ..models import HeatmapNet, heatmap_size
from ..models.losses import heatmap_mse, lifting_loss
from .base import EgoPoseStage, LifterKind, make_lifter


class EndToEnd(EgoPoseStage):
    """batch["image"] -> {"heatmaps": (B, 15, h, h), "pose3d": (B, 16, 3) m, "reconstructed_heatmaps"}.

    heatmap_checkpoint / lifter_checkpoint: HeatmapStage / LiftingStage checkpoints whose weights initialise
    the two networks (their architecture arguments must equal this module's; a mismatch is an error). Loss:
    lambda_2d x heatmap MSE where 2D labels exist (joint_weight) + the lifting loss, 3D terms only where
    has_3d, reconstruction against the (detached) predicted heatmaps. A saved EndToEnd checkpoint holds all
    weights, so rebuilding it (load_stage) does not read the two stage files again.
    """

    monitor = ("val/mpjpe_mm", "min")
    FROM_STATE_DICT = ("heatmap_checkpoint", "lifter_checkpoint", "pretrained")

    def __init__(self, heatmap_checkpoint: str | None = None, lifter_checkpoint: str | None = None,
                 backbone_depth: Literal[18, 34, 50, 101] = 101, pretrained: str | None = None,
                 image_size: int = 368, head_channels: int = 256, lifter: LifterKind = "dual",
                 latent_dim: int = 20, hidden: int = 512, pose_hidden: int = 32, lambda_2d: float = 1.0,
                 lambda_hm: float = 1e-3, lambda_p: float = 1e-1, lambda_theta: float = -1e-2,
                 lambda_L: float = 0.5, pck_threshold: float = 0.1, lr: float = 1e-3, weight_decay: float = 0.0,
                 scheduler: Literal["none", "step"] = "none", step_size: int = 1, gamma: float = 0.1):
        super().__init__(lr, weight_decay, scheduler, step_size, gamma)
        self.save_hyperparameters()
        self.image_size, self.heatmap_size = image_size, heatmap_size(image_size)
        self.lambda_2d = lambda_2d
        self.lambdas = dict(lambda_hm=lambda_hm, lambda_p=lambda_p, lambda_theta=lambda_theta, lambda_L=lambda_L)
        self.heatmap_net = HeatmapNet(backbone_depth, pretrained=pretrained, head_channels=head_channels)
        self.lifter = make_lifter(lifter, self.heatmap_size, latent_dim, hidden, pose_hidden)
        if heatmap_checkpoint is not None:
            from .heatmap import HeatmapStage

            stage = load_stage(heatmap_checkpoint, HeatmapStage)
            _check_same(heatmap_checkpoint, stage.hparams, dict(backbone_depth=backbone_depth, image_size=image_size,
                                                                head_channels=head_channels))
            self.heatmap_net.load_state_dict(stage.net.state_dict())
        if lifter_checkpoint is not None:
            from .lifting import LiftingStage

            stage = load_stage(lifter_checkpoint, LiftingStage, overrides={"input": "pose_only", "heatmap_checkpoint": None})
            _check_same(lifter_checkpoint, stage.hparams, dict(lifter=lifter, heatmap_size=self.heatmap_size,
                                                               latent_dim=latent_dim, hidden=hidden,
                                                               pose_hidden=pose_hidden))
            self.lifter.load_state_dict(stage.lifter.state_dict())
        self.val_pck, self.test_pck = PCK(pck_threshold, image_size), PCK(pck_threshold, image_size)
        self.val_pose_metrics, self.test_pose_metrics = PoseMetrics(), PoseMetrics(pa=True)

    def forward(self, batch: dict, reconstruct: bool = True) -> dict[str, torch.Tensor]:
        heatmaps = self.heatmap_net(batch["image"])
        pose, recon = self.lifter(heatmaps, reconstruct=reconstruct)
        out = {"heatmaps": heatmaps, "pose3d": pose}
        if recon is not None:
            out["reconstructed_heatmaps"] = recon
        return out

    def loss(self, batch: dict, out: dict) -> tuple[torch.Tensor, dict]:
        loss2d = heatmap_mse(out["heatmaps"], batch["heatmaps"], batch["joint_weight"])
        loss3d, parts = lifting_loss(out["pose3d"], batch["pose3d"], batch["pose3d_mask"], batch["has_3d"],
                                     out.get("reconstructed_heatmaps"), out["heatmaps"].detach(), **self.lambdas)
        return self.lambda_2d * loss2d + loss3d, {"heatmap_mse": loss2d.detach(), **parts}

    def update_metrics(self, prefix: str, batch: dict, out: dict) -> None:
        self._update_pck(getattr(self, f"{prefix}_pck"), out["heatmaps"], batch, self.image_size)
        self._update_pose(getattr(self, f"{prefix}_pose_metrics"), out["pose3d"], batch)


def _check_same(path: str, saved, wanted: dict) -> None:
    """Raise when a stage checkpoint's architecture arguments differ from the ones asked for."""
    diff = {k: (saved.get(k), v) for k, v in wanted.items() if saved.get(k) != v}
    if diff:
        raise ValueError(f"{path}: architecture differs from this EndToEnd's arguments "
                         + ", ".join(f"{k}: checkpoint {a!r} vs {b!r}" for k, (a, b) in diff.items()))
