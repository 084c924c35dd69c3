"""What the three stages share: optimiser / scheduler from init args, the checkpoint stage tag, metric
computation and logging at epoch end, predict_step, and the lifter factory.

Metrics: `val_losses` / `test_losses` (LossMeans: the loss and its parts) in every stage,
`val_pose_metrics` / `test_pose_metrics` (PoseMetrics) and `val_pck` / `test_pck` (PCK) where a stage has
them. They are computed in on_{validation,test}_epoch_end on every rank (DDP-safe and exact over ranks,
also for a rank with fewer or no batches: Metric objects are never passed to self.log), their scalars
logged as `val/<name>` / `test/<name>`, then reset. After a test epoch `self.last_test_results` holds
the full breakdown as plain floats / lists: {"pose": PoseMetrics.compute() (with PA), "pck":
PCK.compute()} (keys present where the stage has them).
"""

from __future__ import annotations

from typing import Any, Literal

import lightning as L
import torch
from torch import nn

from ..checkpoints import STAGE_KEY
from ..data.batch import normalise_images
from ..data.heatmaps import decode, heatmap_to_image
from ..metrics import PCK, LossMeans, PoseMetrics, to_python
from ..models import CoordinateLifter, DualBranchLifter
from ..models.losses import LOSS_NAMES

LifterKind = Literal["dual", "single", "coordinate"]


def make_lifter(kind: str, heatmap_size: int, latent_dim: int, hidden: int, pose_hidden: int) -> nn.Module:
    """"dual" / "single": DualBranchLifter (single_branch for "single"); "coordinate": CoordinateLifter."""
    if kind == "coordinate":
        return CoordinateLifter(heatmap_size)
    if kind not in ("dual", "single"):
        raise ValueError(f"lifter must be 'dual', 'single' or 'coordinate', got {kind!r}")
    return DualBranchLifter(heatmap_size, latent_dim, single_branch=kind == "single", hidden=hidden,
                            pose_hidden=pose_hidden)


class EgoPoseStage(L.LightningModule):
    """Base class. Subclasses call `self.save_hyperparameters()` (plain typed init args only)."""

    monitor: tuple[str, str] = ("val/loss", "min")  # read by the CLI's best-checkpoint callback
    FROM_STATE_DICT: tuple[str, ...] = ()  # init args whose weights a saved checkpoint already holds

    def __init__(self, lr: float = 1e-3, weight_decay: float = 0.0, scheduler: Literal["none", "step"] = "none",
                 step_size: int = 1, gamma: float = 0.1):
        super().__init__()
        self.lr, self.weight_decay = lr, weight_decay
        self.scheduler, self.step_size, self.gamma = scheduler, step_size, gamma
        self.last_test_results: dict[str, Any] = {}
        self.val_losses, self.test_losses = LossMeans(LOSS_NAMES), LossMeans(LOSS_NAMES)

    # -- optimisation ---------------------------------------------------------------------------
    def configure_optimizers(self):
        """Adam(lr, weight_decay) over trainable parameters; StepLR(step_size epochs, gamma) when asked."""
        params = [p for p in self.parameters() if p.requires_grad]
        opt = torch.optim.Adam(params, lr=self.lr, weight_decay=self.weight_decay)
        if self.scheduler == "none":
            return opt
        if self.scheduler == "step":
            sched = torch.optim.lr_scheduler.StepLR(opt, step_size=self.step_size, gamma=self.gamma)
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}
        raise ValueError(f"scheduler must be 'none' or 'step', got {self.scheduler!r}")

    def on_after_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        """The loaders' uint8 batch["image"] -> float32 IMAGENET-normalised, on the device (data/batch.py)."""
        if isinstance(batch, dict) and torch.is_tensor(batch.get("image")) and batch["image"].dtype == torch.uint8:
            batch = {**batch, "image": normalise_images(batch["image"])}
        return batch

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[STAGE_KEY] = type(self).__name__

    # -- metrics --------------------------------------------------------------------------------
    def _update_pose(self, metric: PoseMetrics, pose: torch.Tensor, batch: dict) -> None:
        """PoseMetrics on the samples / joints with 3D (pose3d_mask x has_3d)."""
        mask = batch["pose3d_mask"] * batch["has_3d"].to(batch["pose3d_mask"].dtype)[:, None]
        action = batch.get("action")
        if action is None:
            action = torch.full(pose.shape[:1], -1, dtype=torch.long, device=pose.device)
        metric.update(pose, batch["pose3d"], mask, action)

    def _update_pck(self, metric: PCK, heatmaps: torch.Tensor, batch: dict, image_size: int) -> None:
        """PCK of the heatmap argmax (sub-pixel), in model-input pixels."""
        coords, _ = decode(heatmaps.detach().float())
        metric.update(heatmap_to_image(coords, image_size, heatmaps.shape[-1]), batch["kp2d"], batch["joint_weight"])

    def _epoch_metrics(self, prefix: str) -> dict[str, Any]:
        """Compute, log scalars as `<prefix>/<name>`, reset; return the breakdown as python values."""
        losses = getattr(self, f"{prefix}_losses")
        for name, value in losses.compute().items():
            self.log(f"{prefix}/{name}", value.float(), prog_bar=name == "loss", sync_dist=False)
        losses.reset()
        results: dict[str, Any] = {}
        for kind in ("pose", "pck"):
            metric = getattr(self, f"{prefix}_pose_metrics" if kind == "pose" else f"{prefix}_pck", None)
            if metric is None:
                continue
            values = metric.compute()
            for name, value in values.items():
                if value.ndim == 0:
                    self.log(f"{prefix}/{name}", value.float(), sync_dist=False)
            results[kind] = to_python(values)
            metric.reset()
        return results

    def on_validation_epoch_end(self) -> None:
        self._epoch_metrics("val")

    def on_test_epoch_end(self) -> None:
        self.last_test_results = self._epoch_metrics("test")

    def _log_losses(self, prefix: str, loss: torch.Tensor, parts: dict[str, torch.Tensor], batch_size: int) -> None:
        """train: logged per step; val / test: accumulated in `<prefix>_losses`, logged at epoch end."""
        if prefix != "train":
            getattr(self, f"{prefix}_losses").update({"loss": loss, **parts}, batch_size)
            return
        self.log("train/loss", loss.detach(), prog_bar=True, batch_size=batch_size)
        for name, value in parts.items():
            self.log(f"train/{name}", value, batch_size=batch_size)

    # -- steps ----------------------------------------------------------------------------------
    def loss(self, batch: dict, out: dict) -> tuple[torch.Tensor, dict]:
        raise NotImplementedError

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        out = self(batch)
        loss, parts = self.loss(batch, out)
        self._log_losses("train", loss, parts, len(out[next(iter(out))]))
        return loss

    def _eval_step(self, prefix: str, batch: dict) -> dict:
        out = self(batch)
        loss, parts = self.loss(batch, out)
        self._log_losses(prefix, loss, parts, len(out[next(iter(out))]))
        self.update_metrics(prefix, batch, out)
        return out

    def update_metrics(self, prefix: str, batch: dict, out: dict) -> None:
        raise NotImplementedError

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step("val", batch)

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step("test", batch)

    def predict_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> dict:
        """The forward outputs without the heatmap reconstruction, on CPU, plus the sample keys."""
        out = {k: v.detach().cpu() for k, v in self(batch, reconstruct=False).items()}
        if "key" in batch:
            out["key"] = list(batch["key"])
        return out
