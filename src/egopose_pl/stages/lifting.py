"""Stage 2 LightningModule: heatmaps -> 3D pose (+ heatmap reconstruction with the dual-branch lifter)."""

from __future__ import annotations

import dataclasses
from typing import Literal

import torch

from ..evaluation.metrics import PoseMetrics
from ..inference.model import load_heatmap_net, load_lifter
from ..models import HeatmapNetConfig, LifterConfig, lift_views
from ..models.losses import LossWeights, lifting_loss
from .base import EgoPoseStage, OptimConfig, StageOutput, read_init_weights


class LiftingStage(EgoPoseStage):
    """Lifter input (B, 15, h, h) -> StageOutput(pose3d=(B, 16, 3) m Neck-relative, lifter_input, heatmaps,
    reconstructed_heatmaps=(B, 15, h, h) when the lifter has a heatmap decoder and reconstruct=True).

    heatmap_source="pose_only": the lifter reads batch["input_heatmaps"] (heatmaps rendered from 2D labels
    with detector-like corruption, no images); "stage1": it reads the heatmaps a frozen HeatmapNet predicts
    from batch["image"] (its weights from `heatmap_checkpoint`, kept in eval mode and saved with this stage's
    weights; `heatmap_net`, its architecture, is read from that checkpoint and recorded in this stage's
    hyper-parameters, so a saved checkpoint rebuilds without the stage-1 file). The reconstruction target is
    the lifter's input. lifter_checkpoint: a checkpoint holding a lifter of the same architecture (a LiftingStage
    or EndToEnd) whose weights initialise this one, e.g. the pose-only lifter fine-tuned on stage-1 heatmaps.
    Loss: models.losses.lifting_loss with `loss` weights (the paper's by default).

    lifter.views V > 1 (a stereo rig): the lifter input is per view, batch["input_heatmaps"] (B, V, 15, h, h)
    or the frozen HeatmapNet run on each of batch["image"]'s V views (B, V, 3, S, S); the lifter reads the views
    stacked (B, V x 15, h, h) and gives the pose in the device frame, the StageOutput maps (B, V, 15, h, h).
    """

    monitor = ("val/mpjpe_mm", "min")
    WEIGHT_SOURCES = ("heatmap_checkpoint", "lifter_checkpoint")

    def __init__(self, image_size: int = 368, lifter: LifterConfig = LifterConfig(),
                 heatmap_source: Literal["pose_only", "stage1"] = "pose_only", heatmap_checkpoint: str | None = None,
                 heatmap_net: HeatmapNetConfig | None = None, lifter_checkpoint: str | None = None,
                 loss: LossWeights = LossWeights(), optim: OptimConfig = OptimConfig()):
        super().__init__(image_size, optim, lifter.views)
        self.save_init_arguments()
        self.reads_images = heatmap_source == "stage1"
        self.loss_weights = loss
        self.lifter = lifter.build(self.heatmap_size)
        if lifter_checkpoint is not None:
            saved = read_init_weights("lifter_checkpoint", lifter_checkpoint, load_lifter)
            saved.check(lifter, image_size)
            self.lifter.load_state_dict(saved.net.state_dict())
        self.heatmap_net = None
        if heatmap_source == "stage1":
            self.heatmap_net = self._stage1_net(heatmap_checkpoint, heatmap_net).requires_grad_(False).eval()
        elif heatmap_checkpoint is not None or heatmap_net is not None:
            raise ValueError("heatmap_checkpoint and heatmap_net are only used with heatmap_source='stage1'")
        self.val_pose_metrics = PoseMetrics()
        self.test_pose_metrics = PoseMetrics(pa=True)

    def _stage1_net(self, checkpoint: str | None, config: HeatmapNetConfig | None):
        """The frozen HeatmapNet: from `checkpoint` (its architecture recorded in self.hparams), or built from
        `config` (a saved LiftingStage being rebuilt: its state_dict holds the weights)."""
        if checkpoint is None:
            if config is None:
                raise ValueError("LiftingStage(heatmap_source='stage1') needs heatmap_checkpoint (a HeatmapStage "
                                 "checkpoint), or heatmap_net when a saved LiftingStage holds the weights")
            return config.build()
        saved = read_init_weights("heatmap_checkpoint", checkpoint, load_heatmap_net)
        saved.check(config or saved.config, self.image_size)
        self.hparams["heatmap_net"] = dataclasses.asdict(saved.config)
        return saved.net

    def frozen_modules(self) -> list[torch.nn.Module]:
        """The stage-1 network (heatmap_source 'stage1') is never trained: eval mode throughout."""
        return [] if self.heatmap_net is None else [self.heatmap_net]

    def lifter_input(self, batch: dict) -> torch.Tensor:
        """(B, 15, h, h), with views > 1 (B, V, 15, h, h): batch["input_heatmaps"] (pose_only) or the frozen net's
        output on batch["image"] (on a CUDA device under bfloat16 autocast whatever the trainer's precision: it
        is not trained, float32 maps)."""
        if self.heatmap_net is not None:
            image = self.view_input(batch, "image")
            with torch.no_grad(), torch.autocast("cuda", torch.bfloat16, enabled=image.device.type == "cuda"):
                return self.heatmap_net(image).float()
        if "input_heatmaps" not in batch:
            raise KeyError("LiftingStage(heatmap_source='pose_only') needs batch['input_heatmaps'] (keys: "
                           f"{sorted(batch)})")
        return self.view_input(batch, "input_heatmaps")

    def forward(self, batch: dict, reconstruct: bool = True) -> StageOutput:
        x = self.lifter_input(batch)
        pose, recon = lift_views(self.lifter, x, self.views, reconstruct)
        return StageOutput(heatmaps=x if self.heatmap_net is not None else None, lifter_input=x, pose3d=pose,
                           reconstructed_heatmaps=recon)

    def loss(self, batch: dict, out: StageOutput) -> tuple[torch.Tensor, dict]:
        return lifting_loss(out.pose3d, batch["pose3d"], batch["pose3d_mask"], batch["has_3d"],
                            out.reconstructed_heatmaps, out.lifter_input, self.loss_weights)

    def update_metrics(self, prefix: str, batch: dict, out: StageOutput) -> None:
        self._update_pose(getattr(self, f"{prefix}_pose_metrics"), out.pose3d, batch)
