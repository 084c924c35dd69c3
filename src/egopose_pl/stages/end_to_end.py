"""End-to-end LightningModule: image -> HeatmapNet -> lifter, initialised from the two stage checkpoints."""

from __future__ import annotations

import torch

from ..evaluation.metrics import PoseMetrics
from ..inference.model import load_heatmap_net, load_lifter
from ..models import HeatmapNetConfig, LifterConfig, lift_views, stack_views
from ..models.losses import LossWeights, heatmap_sse, lifting_loss
from .base import EgoPoseStage, OptimConfig, StageOutput, read_init_weights


class EndToEnd(EgoPoseStage):
    """batch["image"] -> StageOutput(heatmaps=(B, 15, h, h), pose3d=(B, 16, 3) m, reconstructed_heatmaps).

    heatmap_checkpoint / lifter_checkpoint: checkpoints holding a heatmap net / a lifter (HeatmapStage /
    LiftingStage, or another EndToEnd) whose weights initialise the two networks; their architecture and
    input size must equal this module's (a mismatch is an error naming the file). Loss: lambda_2d x the
    per-sample heatmap SSE (models.losses.heatmap_sse: summed over the labelled joints' maps, like the
    reconstruction term, so lambda_2d balances it against the 3D terms at any heatmap size) + the lifting
    loss, 3D terms only where has_3d, reconstruction against the (detached) predicted heatmaps. A saved
    EndToEnd checkpoint holds all weights, so rebuilding it (stages.load_stage) does not read the two stage
    files again.

    heatmap_lr_scale: the heatmap network's learning rate as a multiple of optim.lr (the lifter's).
    freeze_batchnorm: the heatmap network's BatchNorm layers stay in eval mode while training (running
    statistics from stage 1 are kept; their affine weights still train), as usual when fine-tuning a
    network with small batches.

    lifter.views V > 1 (a stereo rig): batch["image"] (B, V, 3, S, S); the heatmap network runs on every view
    (shared weights, heatmaps (B, V, 15, h, h)), the lifter reads them stacked (B, V x 15, h, h) and gives the
    pose in the device frame; the 2D term sums over both views' maps of a sample (as the reconstruction does),
    val/pck counts every view's joints, val/pck_view<v> each view's. heatmap_checkpoint may hold a mono or a
    stereo HeatmapStage's network, lifter_checkpoint must hold a lifter of the same views.
    """

    monitor = ("val/mpjpe_mm", "min")
    WEIGHT_SOURCES = ("heatmap_checkpoint", "lifter_checkpoint", "pretrained")

    def __init__(self, image_size: int = 368, heatmap_net: HeatmapNetConfig = HeatmapNetConfig(),
                 lifter: LifterConfig = LifterConfig(), heatmap_checkpoint: str | None = None,
                 lifter_checkpoint: str | None = None, pretrained: str | None = None, lambda_2d: float = 0.007,
                 loss: LossWeights = LossWeights(), pck_threshold: float = 0.1,
                 optim: OptimConfig = OptimConfig(), heatmap_lr_scale: float = 1.0, freeze_batchnorm: bool = False):
        super().__init__(image_size, optim, lifter.views)
        self.save_init_arguments()
        self.lambda_2d, self.loss_weights = lambda_2d, loss
        self.heatmap_lr_scale, self.freeze_batchnorm = heatmap_lr_scale, freeze_batchnorm
        self.heatmap_net = heatmap_net.build(pretrained)
        self.lifter = lifter.build(self.heatmap_size)
        for name, path, target, load, config in (
                ("heatmap_checkpoint", heatmap_checkpoint, self.heatmap_net, load_heatmap_net, heatmap_net),
                ("lifter_checkpoint", lifter_checkpoint, self.lifter, load_lifter, lifter)):
            if path is not None:
                saved = read_init_weights(name, path, load)
                saved.check(config, image_size)
                target.load_state_dict(saved.net.state_dict())
        self.add_pck(pck_threshold)
        self.val_pose_metrics, self.test_pose_metrics = PoseMetrics(), PoseMetrics(pa=True)

    def frozen_modules(self) -> list[torch.nn.Module]:
        """freeze_batchnorm: the heatmap network's BatchNorm layers (running statistics kept)."""
        if not self.freeze_batchnorm:
            return []
        return [m for m in self.heatmap_net.modules() if isinstance(m, torch.nn.BatchNorm2d)]

    def parameter_groups(self) -> list[dict]:
        """The lifter at the lr, the heatmap network at heatmap_lr_scale x the lr."""
        lifter, stage1 = ([p for p in net.parameters() if p.requires_grad] for net in (self.lifter, self.heatmap_net))
        return [{"params": lifter}, {"params": stage1, "lr_scale": self.heatmap_lr_scale}]

    def forward(self, batch: dict, reconstruct: bool = True) -> StageOutput:
        heatmaps = self.heatmap_net(self.view_input(batch, "image"))
        pose, recon = lift_views(self.lifter, heatmaps, self.views, reconstruct)
        return StageOutput(heatmaps=heatmaps, lifter_input=heatmaps, pose3d=pose,
                           reconstructed_heatmaps=recon)

    def loss(self, batch: dict, out: StageOutput) -> tuple[torch.Tensor, dict]:
        loss2d = heatmap_sse(*(stack_views(x, self.views) for x in (out.heatmaps, batch["heatmaps"],
                                                                    batch["joint_weight"])))
        loss3d, parts = lifting_loss(out.pose3d, batch["pose3d"], batch["pose3d_mask"], batch["has_3d"],
                                     out.reconstructed_heatmaps, out.heatmaps.detach(), self.loss_weights)
        return self.lambda_2d * loss2d + loss3d, {"heatmap_sse": loss2d.detach(), **parts}

    def update_metrics(self, prefix: str, batch: dict, out: StageOutput) -> None:
        self._update_pck(prefix, out.heatmaps, batch)
        self._update_pose(getattr(self, f"{prefix}_pose_metrics"), out.pose3d, batch)
