"""Callbacks that own side effects: results files after testing, heatmap and 3D-pose figures.

Figures are PNG files under `<log dir>/figures/...` (readable with any logger, the CSV logger
included) and images in every configured logger that takes them: TensorBoard, MLflow (run artifacts under
figures/), Weights & Biases and any logger with W&B's `log_image(key, images, step)`, Comet. Only global rank 0
draws.
Stages (stages/base.py) return a StageOutput from `forward(batch)`, decode heatmaps with their `codec`
and set `last_test_results` in `on_test_epoch_end`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.loggers import CometLogger, CSVLogger, Logger, MLFlowLogger, TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_warn

from ..data.batch import PER_VIEW_FIELDS
from ..data.heatmaps import HeatmapCodec
from ..stages import StageOutput
from . import viz
from .report import write_report


def log_dir(trainer: pl.Trainer) -> Path:
    """The run's log directory (the first logger's version folder), else default_root_dir.

    Not `trainer.log_dir`: that broadcasts from rank 0, a collective that deadlocks DDP when only rank 0
    calls it (the figure and report callbacks write on rank 0 only)."""
    logger = trainer.loggers[0] if trainer.loggers else None
    if logger is None:
        return Path(trainer.default_root_dir)
    path = logger.log_dir if isinstance(logger, (TensorBoardLogger, CSVLogger)) else logger.save_dir
    return Path(path or trainer.default_root_dir)


def log_image(trainer: pl.Trainer, tag: str, image: np.ndarray, step: int) -> Path:
    """Write `image` (H, W, 3) uint8 RGB to <log dir>/figures/<tag>_step<step>.png and send it to every logger
    that takes images (send_image). Returns the PNG path."""
    path = log_dir(trainer) / "figures" / figure_name(tag, step)
    viz.save_png(path, image)
    for logger in trainer.loggers:
        send_image(logger, tag, image, step)
    return path


def figure_name(tag: str, step: int) -> str:
    """The file name (a path below figures/) of the figure `tag` at `step`."""
    return f"{tag}_step{step:07d}.png"


def send_image(logger: Logger, tag: str, image: np.ndarray, step: int) -> bool:
    """`image` (H, W, 3) uint8 RGB to `logger` by its own image API, named by `tag` (MLflow: the run artifact
    figures/<figure_name>); False for a logger without one (CSV: the PNG file is its copy)."""
    if isinstance(logger, TensorBoardLogger):
        logger.experiment.add_image(tag, image, step, dataformats="HWC")
    elif isinstance(logger, MLFlowLogger):
        logger.experiment.log_image(logger.run_id, image, artifact_file=f"figures/{figure_name(tag, step)}")
    elif isinstance(logger, CometLogger):
        logger.experiment.log_image(image, name=figure_name(tag, step), step=step)
    elif callable(getattr(logger, "log_image", None)):  # WandbLogger's signature
        logger.log_image(key=tag, images=[image], step=step)
    else:
        return False
    return True


def _first(batch: dict, n: int) -> dict:
    """The first n samples of a batch, detached, on the CPU (per-sample lists sliced; a stereo batch's `views`
    names kept whole)."""
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            out[k] = v[:n].detach().cpu()
        elif isinstance(v, (list, tuple)):
            out[k] = list(v if k == "views" else v[:n])
    return out


def _one_view(batch: dict, out: StageOutput, v: int) -> tuple[dict, StageOutput]:
    """View v of a stereo batch and of its stage's output, as a mono batch and output (data/batch.py)."""
    def maps(t: torch.Tensor | None) -> torch.Tensor | None:
        return None if t is None else t[:, v]

    mono = {k: (t[:, v] if k in PER_VIEW_FIELDS else t) for k, t in batch.items() if k != "views"}
    return mono, StageOutput(heatmaps=maps(out.heatmaps), lifter_input=maps(out.lifter_input), pose3d=out.pose3d,
                             reconstructed_heatmaps=maps(out.reconstructed_heatmaps))


@torch.no_grad()
def _forward_eval(pl_module: pl.LightningModule, batch: dict) -> StageOutput:
    """forward(batch) in eval mode (BatchNorm statistics untouched), mode restored afterwards; on the CPU."""
    was_training = pl_module.training
    pl_module.eval()
    try:
        moved = {k: (v.to(pl_module.device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
        out = pl_module(moved)
    finally:
        pl_module.train(was_training)
    return out.detached()


class _FigureLogger(pl.Callback):
    """Shared schedule: every `every_n_steps` training steps (0: never) and at each validation end,
    on the first `num_samples` samples of the current (training) / first (validation) batch."""

    tag = "figure"

    def __init__(self, every_n_steps: int = 500, num_samples: int = 2):
        if every_n_steps < 0 or num_samples < 1:
            raise ValueError("every_n_steps must be >= 0 and num_samples >= 1")
        self.every_n_steps, self.num_samples = every_n_steps, num_samples
        self._val_batch: dict | None = None
        self.written: list[Path] = []

    def figure(self, batch: dict, out: StageOutput, codec: HeatmapCodec) -> list[np.ndarray]:
        """One RGB image per sample; [] when the batch / output lacks what this figure needs."""
        raise NotImplementedError

    def _log(self, trainer, pl_module, batch, split: str) -> None:
        out = _forward_eval(pl_module, batch)
        for i, image in enumerate(self.figure(batch, out, pl_module.codec)):
            self.written.append(log_image(trainer, f"{self.tag}/{split}_{i}", image, trainer.global_step))

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if self.every_n_steps and trainer.is_global_zero and step % self.every_n_steps == 0:
            self._log(trainer, pl_module, _first(batch, self.num_samples), "train")

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if batch_idx == 0 and dataloader_idx == 0 and trainer.is_global_zero and not trainer.sanity_checking:
            self._val_batch = _first(batch, self.num_samples)

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        if self._val_batch is not None and trainer.is_global_zero:
            self._log(trainer, pl_module, self._val_batch, "val")
        self._val_batch = None


class HeatmapReconstructionLogger(_FigureLogger):
    """Per sample, side by side: the input image (when the batch has one) with GT (green) and predicted
    (red, decoded from out.heatmaps) 2D skeletons, the GT heatmaps, the stage-1 heatmaps (out.heatmaps),
    the lifter's input when it is not those (the pose-only rendered maps, out.lifter_input) and the heatmaps
    the second branch reconstructed from the latent code (out.reconstructed_heatmaps)."""

    tag = "heatmaps"

    def __init__(self, every_n_steps: int = 500, num_samples: int = 2, cell: int = 48):
        super().__init__(every_n_steps, num_samples)
        self.cell = cell

    def figure(self, batch: dict, out: StageOutput, codec: HeatmapCodec) -> list[np.ndarray]:
        """Mono: one row of panels per sample; stereo (batch["views"]): one row per view, named, stacked."""
        if out.heatmaps is None and out.lifter_input is None and out.reconstructed_heatmaps is None:
            return []
        if not batch.get("views"):
            return self._rows(batch, out, codec)
        rows = [self._rows(*_one_view(batch, out, v), codec) for v in range(len(batch["views"]))]
        return [viz.tile([viz.label(row, f"view {name}") for name, row in zip(batch["views"], per_sample)], cols=1)
                for per_sample in zip(*rows)]

    def _rows(self, batch: dict, out: StageOutput, codec: HeatmapCodec) -> list[np.ndarray]:
        rendered_input = out.lifter_input if out.heatmaps is None else None
        grids = [(name, maps) for name, maps in (("GT heatmaps", batch.get("heatmaps")),
                                                 ("stage-1 heatmaps", out.heatmaps),
                                                 ("lifter input", rendered_input),
                                                 ("reconstructed", out.reconstructed_heatmaps)) if maps is not None]
        height = 3 * self.cell
        images = []
        for i in range(out.batch_size):
            panels = []
            if "image" in batch:
                img = viz.to_uint8_image(batch["image"][i])
                if "kp2d" in batch:
                    img = viz.draw_skeleton_2d(img, batch["kp2d"][i].numpy(), viz.GT_COLOR)
                if out.heatmaps is not None:
                    xy, _ = codec.decode(out.heatmaps[i].numpy())
                    img = viz.draw_skeleton_2d(img, xy, viz.PRED_COLOR)
                panels.append(viz.label(viz.fit_height(img, height), "input: GT green, pred red"))
            panels += [viz.label(viz.heatmap_grid(maps[i], cell=self.cell), name) for name, maps in grids]
            images.append(viz.hconcat(panels))
        return images


class PoseFigureLogger(_FigureLogger):
    """Per sample: GT (green, where the sample has 3D) and predicted (red) 3D skeletons, orthographic
    front / side / top views of the camera frame (Neck-relative, metres)."""

    tag = "pose3d"

    def __init__(self, every_n_steps: int = 500, num_samples: int = 2, size: int = 192):
        super().__init__(every_n_steps, num_samples)
        self.size = size

    def figure(self, batch: dict, out: StageOutput, codec: HeatmapCodec) -> list[np.ndarray]:
        pred = out.pose3d
        if pred is None:
            return []
        images = []
        for i in range(len(pred)):
            gt = None
            if "pose3d" in batch and ("has_3d" not in batch or bool(batch["has_3d"][i])):
                gt = batch["pose3d"][i].numpy().copy()
                if "pose3d_mask" in batch:
                    gt[batch["pose3d_mask"][i].numpy() <= 0] = np.nan
            images.append(viz.pose3d_image([gt, pred[i].numpy()], size=self.size)
                          if gt is not None else viz.pose3d_image([pred[i].numpy()], colors=(viz.PRED_COLOR,),
                                                                 size=self.size))
        return images


class ResultsReport(pl.Callback):
    """After `trainer.test`: write results.json / .md / .csv from `pl_module.last_test_results` into
    the log directory (or `out_dir`); their paths are the run's last line."""

    def __init__(self, out_dir: str | None = None, title: str | None = None):
        self.out_dir, self.title = out_dir, title
        self.paths: dict[str, Path] = {}

    def on_test_end(self, trainer, pl_module) -> None:
        results: Any = getattr(pl_module, "last_test_results", None)
        self.paths = {}
        if not trainer.is_global_zero:
            return
        try:
            self.paths = write_report(results or {}, self.out_dir or log_dir(trainer),
                                      title=self.title or type(pl_module).__name__)
        except ValueError as e:
            rank_zero_warn(f"ResultsReport: {type(pl_module).__name__}.last_test_results unusable ({e}); "
                           "no results files written")

    def teardown(self, trainer, pl_module, stage: str) -> None:
        if stage == "test" and self.paths and trainer.is_global_zero:  # after Lightning's table: the last line
            print("results: " + ", ".join(str(p) for p in self.paths.values()))


