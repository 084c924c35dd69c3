"""PosePredictionWriter: `egopose predict` outputs (3D poses, 2D joints, keys) as predictions.npz.

See docs/inference.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter

from ..evaluation.callbacks import log_dir
from ..skeleton import HEATMAP_JOINTS, JOINTS
from ..stages import StageOutput


class PosePredictionWriter(BasePredictionWriter):
    """`egopose predict`: collect the stage's predict_step outputs and write, per rank,
    `<out_dir or log dir>/predictions.npz` (`predictions_rank<r>.npz` with several ranks): keys (N,),
    pose3d (N, 16, 3) m Neck-relative camera frame (3D stages; a stereo stage's device frame), kp2d (N, 15, 3)
    x, y in model-input px and the heatmap peak (heatmap stages; per view (N, V, 15, 3) for a stage of V
    views), joints / heatmap_joints names; prints the path and sample count."""

    def __init__(self, out_dir: str | None = None):
        super().__init__(write_interval="batch")
        self.out_dir = out_dir
        self.path: Path | None = None
        self._parts: dict[str, list] = {}

    def on_predict_epoch_start(self, trainer, pl_module) -> None:
        self._parts = {"keys": [], "pose3d": [], "kp2d": []}

    def write_on_batch_end(self, trainer, pl_module, prediction: StageOutput, batch_indices, batch, batch_idx,
                           dataloader_idx):
        if prediction.pose3d is not None:
            self._parts["pose3d"].append(prediction.pose3d.numpy())
        heatmaps = prediction.heatmaps if prediction.heatmaps is not None else prediction.lifter_input
        if heatmaps is not None:
            xy, peak = pl_module.codec.decode(heatmaps)
            self._parts["kp2d"].append(torch.cat([xy, peak[..., None]], -1).numpy())
        keys = batch.get("key") if isinstance(batch, dict) else None
        n = prediction.batch_size
        self._parts["keys"].extend(list(keys) if keys is not None else [f"{batch_idx}_{i}" for i in range(n)])

    def on_predict_epoch_end(self, trainer, pl_module) -> None:
        name = "predictions.npz" if trainer.world_size == 1 else f"predictions_rank{trainer.global_rank}.npz"
        self.path = Path(self.out_dir or log_dir(trainer)) / name
        self.path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {k: np.concatenate(v) for k, v in self._parts.items() if k != "keys" and v}
        np.savez(self.path, keys=np.array(self._parts["keys"], dtype=str), joints=np.array(JOINTS),
                 heatmap_joints=np.array(HEATMAP_JOINTS), **arrays)

    def teardown(self, trainer, pl_module, stage: str) -> None:
        if stage == "predict" and self.path is not None:  # after the progress bar: the last line of each rank
            print(f"predictions: {self.path} ({len(self._parts['keys'])} samples)")
