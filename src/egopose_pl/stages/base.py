"""What the three stages share: the optimiser argument group, the typed forward output, the checkpoint stage
tag, metric computation and logging at epoch end, and predict_step.

Metrics: `val_losses` / `test_losses` (LossMeans: the loss and its parts) in every stage,
`val_pose_metrics` / `test_pose_metrics` (PoseMetrics) and `val_pck` / `test_pck` (PCK) where a stage has
them. They are computed in on_{validation,test}_epoch_end on every rank (DDP-safe and exact over ranks,
also for a rank with fewer or no batches: Metric objects are never passed to self.log), their scalars
logged as `val/<name>` / `test/<name>`, then reset. After a test epoch `self.last_test_results` holds
the full breakdown as plain floats / lists: {"pose": PoseMetrics.compute() (with PA), "pck":
PCK.compute()} (keys present where the stage has them).

Views: a stage of `views` V > 1 cameras (a stereo rig) reads batches whose per-camera fields carry a view axis
after the batch one (image (B, V, 3, S, S), heatmaps / input_heatmaps (B, V, K, h, h), joint_weight (B, V, K),
kp2d (B, V, K, 3)); the pose fields stay per sample (pose3d (B, J, 3), device frame). `val_pck` / `test_pck`
count the joints of every view, `val_pck_views` / `test_pck_views` (one PCK per view) are logged as
`<prefix>/pck_view<v>` (v in the batch's view order) and kept in last_test_results the same way.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_info

from ..data.batch import normalise_images
from ..data.device_augment import finish_batch
from ..data.heatmaps import HeatmapCodec
from ..errors import InputError
from ..evaluation.metrics import PCK, LossMeans, PoseMetrics, to_python
from ..models import check_view_count, check_views
from ..models.losses import LOSS_NAMES
from ..training.checkpoints import STAGE_KEY, check_stage

RANDOM_STATE_KEY = "torch_random_state"


@dataclass(frozen=True)
class OptimConfig:
    """Adam(lr, weight_decay); scheduler "step": StepLR(step_size epochs, gamma); "cosine": per step from lr down
    to lr x gamma over the run's steps (Trainer.estimated_stepping_batches: max_steps, or max_epochs x
    batches_per_epoch); "none": constant lr. `lr` is for one device's batch (data.batch_size); under DDP with N
    ranks (global batch N x batch_size, data.batches_per_epoch split over them) Adam runs at lr x sqrt(N), the
    square-root rule for adaptive optimisers (Malladi et al. 2022), gamma's floor with it. `warmup_steps`: the lr
    rises linearly from lr / warmup_steps to lr over the first optimiser steps (with "none" or "cosine"; Adam's
    first steps from a fresh optimiser state are large, which a warm-started stage does not want)."""

    lr: float = 1e-3
    weight_decay: float = 0.0
    scheduler: Literal["none", "step", "cosine"] = "none"
    step_size: int = 1
    gamma: float = 0.1
    warmup_steps: int = 0
    lr_scaling: Literal["none", "linear", "sqrt"] = "sqrt"
    fused: bool | None = None


def lr_scale(rule: str, world_size: int) -> float:
    """The learning-rate multiplier of `world_size` ranks under OptimConfig.lr_scaling `rule`."""
    scales = {"none": 1.0, "linear": float(world_size), "sqrt": math.sqrt(world_size)}
    if rule not in scales:
        raise ValueError(f"optim.lr_scaling must be 'none', 'linear' or 'sqrt', got {rule!r}")
    return scales[rule]


@dataclass
class StageOutput:
    """What a stage's forward returns (None where the stage does not produce it). B samples, K = 15, J = 16;
    a stage of V > 1 views gives every map field per view, (B, V, K, h, h) for (B, K, h, h).

    heatmaps: (B, K, h, h) predicted by a heatmap network (HeatmapStage, EndToEnd, stage-1-input LiftingStage).
    lifter_input: (B, K, h, h) what the lifter read (the predicted heatmaps, or the rendered pose-only maps).
    pose3d: (B, J, 3) metres, Neck-relative camera frame (a stereo rig's device frame).
    reconstructed_heatmaps: (B, K, h, h) from the lifter's second branch.
    """

    heatmaps: torch.Tensor | None = None
    lifter_input: torch.Tensor | None = None
    pose3d: torch.Tensor | None = None
    reconstructed_heatmaps: torch.Tensor | None = None

    def tensors(self) -> list[torch.Tensor | None]:
        """The fields in declaration order (no copies)."""
        return [getattr(self, f.name) for f in dataclasses.fields(self)]

    @property
    def batch_size(self) -> int:
        return len(next(t for t in self.tensors() if t is not None))

    def detached(self, device: str | torch.device = "cpu") -> StageOutput:
        """The same tensors detached, float32, on `device`."""
        return StageOutput(*(None if t is None else t.detach().float().to(device) for t in self.tensors()))


def cosine_factor(step: int, steps: int, floor: float) -> float:
    """The learning-rate multiplier at `step` of a cosine decay from 1 to `floor` over `steps` (floor after)."""
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * min(step, steps) / steps))


def lr_factor(step: int, warmup: int, steps: int | None, floor: float) -> float:
    """The learning-rate multiplier at optimiser `step`: a linear warm-up over `warmup` steps ((step + 1) /
    warmup), times the cosine decay over `steps` (cosine_factor) when `steps` is not None."""
    warm = min(1.0, (step + 1) / warmup) if warmup > 0 else 1.0
    return warm * (1.0 if steps is None else cosine_factor(step, steps, floor))


def broadcast_buffers(module: torch.nn.Module, src: int = 0) -> None:
    """The module's buffers from rank `src` to every rank, one broadcast per dtype (no-op outside DDP)."""
    if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return
    if torch.distributed.get_world_size() == 1:
        return
    buffers = list(module.buffers())
    for dtype in sorted({b.dtype for b in buffers}, key=str):
        group = [b for b in buffers if b.dtype == dtype]
        flat = torch.cat([b.reshape(-1) for b in group])
        torch.distributed.broadcast(flat, src)
        for b, value in zip(group, flat.split([b.numel() for b in group])):
            b.copy_(value.view_as(b))


def plain(value: Any) -> Any:
    """An init argument as a checkpoint may hold it: an argument group (dataclass) as a dict, else itself."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    return value


class EgoPoseStage(L.LightningModule):
    """Base class. Subclasses call `self.save_init_arguments()` (plain values and argument-group dataclasses,
    saved as dicts) and set `reads_images`.

    Uniform attributes: `codec` (HeatmapCodec of the model input: `image_size`, `heatmap_size`), `views` (cameras
    per sample: 1 mono, V > 1 a batch with a view axis, see the module notes), `reads_images`
    (batches carry `image`; else the lifter reads the pose-only `input_heatmaps`), `monitor` (the metric and
    direction of the CLI's best checkpoint), `WEIGHT_SOURCES` (init arguments naming files whose weights a
    saved checkpoint of the stage already holds: set to None when it is rebuilt, stages.load_stage).
    """

    monitor: tuple[str, str] = ("val/loss", "min")
    WEIGHT_SOURCES: tuple[str, ...] = ()
    reads_images: bool = True

    def __init__(self, image_size: int, optim: OptimConfig, views: int = 1):
        super().__init__()
        self.codec = HeatmapCodec(image_size)
        self.views = check_view_count(views, type(self).__name__)
        self.optim = optim
        self.last_test_results: dict[str, Any] = {}
        self.val_losses, self.test_losses = LossMeans(LOSS_NAMES), LossMeans(LOSS_NAMES)
        self._resumed_random_state: dict | None = None  # on_load_checkpoint -> on_train_batch_start

    def save_init_arguments(self) -> None:
        """save_hyperparameters of the calling subclass __init__'s arguments, argument groups as plain dicts
        (loggers dump them to YAML; checkpoints load with weights_only), plus `_class_path`, which
        LightningCLI reads back from a `--ckpt_path` checkpoint. Call it first thing in __init__."""
        caller = inspect.currentframe().f_back.f_locals
        names = [n for n in inspect.signature(type(self).__init__).parameters if n != "self"]
        cls = type(self)
        self.save_hyperparameters({"_class_path": f"{cls.__module__}.{cls.__qualname__}",
                                   **{n: plain(caller[n]) for n in names}})

    @property
    def image_size(self) -> int:
        return self.codec.image_size

    @property
    def heatmap_size(self) -> int:
        return self.codec.heatmap_size

    @property
    def world_size(self) -> int:
        """Processes training together: the trainer's world size, 1 outside a Trainer."""
        try:
            return self.trainer.world_size
        except RuntimeError:  # not attached to a Trainer
            return 1

    def frozen_modules(self) -> list[torch.nn.Module]:
        """Submodules that stay in eval mode while the stage trains (none here; LiftingStage: its frozen
        stage-1 network, EndToEnd: stage 1's BatchNorm layers with freeze_batchnorm)."""
        return []

    def train(self, mode: bool = True):
        """nn.Module.train, then frozen_modules() back to eval."""
        super().train(mode)
        for module in self.frozen_modules():
            module.eval()
        return self

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        state, self._resumed_random_state = self._resumed_random_state, None
        if state is not None:
            torch.set_rng_state(state["cpu"])
            if state["cuda"] and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
                torch.cuda.set_rng_state_all(state["cuda"])  # (another GPU count: dropout draws afresh there)

    def on_train_start(self) -> None:
        """Apply the frozen_modules() rule once training starts: Lightning does not call train() at fit start
        (a module is built in train mode), and after each validation it restores every submodule's captured mode,
        which keeps them as set here."""
        self.train(self.training)

    # -- optimisation ---------------------------------------------------------------------------
    def parameter_groups(self) -> list[dict]:
        """Adam's parameter groups, {"params", optional "lr_scale" (x the lr)}: every trainable parameter at the lr
        (EndToEnd gives stage 1 its own rate)."""
        return [{"params": [p for p in self.parameters() if p.requires_grad]}]

    def configure_optimizers(self):
        """Adam(lr x lr_scale(lr_scaling, world size) x each group's lr_scale, weight_decay) over
        parameter_groups(), with the scheduler OptimConfig names."""
        o, n = self.optim, self.world_size
        lr = o.lr * lr_scale(o.lr_scaling, n)
        if n > 1:
            rank_zero_info(f"egopose: lr {o.lr:g} x {lr / o.lr:.4g} ({o.lr_scaling} rule, {n} ranks) = {lr:.4g}")
        groups = [{"params": g["params"], "lr": lr * g.get("lr_scale", 1.0)} for g in self.parameter_groups()]
        fused = self.device.type == "cuda" if o.fused is None else o.fused
        opt = torch.optim.Adam(groups, lr=lr, weight_decay=o.weight_decay, fused=fused)
        if o.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {o.warmup_steps}")
        if o.scheduler == "none" and o.warmup_steps == 0:
            return opt
        if o.scheduler == "step":
            if o.warmup_steps:
                raise ValueError("warmup_steps works with scheduler 'none' or 'cosine', not 'step'")
            sched = torch.optim.lr_scheduler.StepLR(opt, step_size=o.step_size, gamma=o.gamma)
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}
        if o.scheduler in ("none", "cosine"):
            steps = None
            if o.scheduler == "cosine":
                steps = self.trainer.estimated_stepping_batches
                if not 0 < steps < float("inf"):
                    raise ValueError(f"scheduler 'cosine' needs a finite number of steps (max_steps or max_epochs), "
                                     f"got {steps}")
                steps = int(steps)
            sched = torch.optim.lr_scheduler.LambdaLR(opt, functools.partial(lr_factor, warmup=o.warmup_steps,
                                                                             steps=steps, floor=o.gamma))
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
        raise ValueError(f"scheduler must be 'none', 'step' or 'cosine', got {o.scheduler!r}")

    def on_after_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        """On the device: a batch of `data.augment_on: device` warped, changed and given its heatmap targets
        (data/device_augment.py), then the loaders' uint8 batch["image"] -> float32 IMAGENET-normalised
        (data/batch.py)."""
        if isinstance(batch, dict):
            batch = finish_batch(batch, self.codec)
            if torch.is_tensor(batch.get("image")) and batch["image"].dtype == torch.uint8:
                batch = {**batch, "image": normalise_images(batch["image"])}
        return batch

    def on_validation_start(self) -> None:
        """Every buffer (BatchNorm running statistics) from rank 0 to the other ranks: conf/trainer/ddp.yaml turns
        off DDP's broadcast before each forward, so each rank's statistics drift on its own batches. Every rank
        enters validation, so this collective is safe with unequal validation batch counts."""
        broadcast_buffers(self)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """The stage's class and torch's random state (dropout masks; rank 0's, which every rank shares after
        seed_everything), which Lightning does not save."""
        checkpoint[STAGE_KEY] = type(self).__name__
        checkpoint[RANDOM_STATE_KEY] = {"cpu": torch.get_rng_state(),
                                        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else []}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        """A checkpoint of another stage (`--ckpt_path last` in a folder another stage wrote, say) is an
        InputError naming the file and both classes. A fit resumed from it gets the saved random state back at
        its first training batch (after the loaders' iterators, which draw from it, are made), so its dropout
        masks are the uninterrupted run's."""
        path = self._trainer.ckpt_path if self._trainer is not None else "checkpoint"
        check_stage(path, checkpoint.get(STAGE_KEY), [type(self).__name__])
        if self._trainer is not None and self._trainer.state.fn == "fit":
            self._resumed_random_state = checkpoint.get(RANDOM_STATE_KEY)
        saved = (checkpoint.get("hyper_parameters") or {}).get("lifter")
        if isinstance(saved, dict) and saved.get("views", 1) != self.views:
            raise InputError(f"{path}: its lifter reads {saved.get('views', 1)} view(s), this "
                             f"{type(self).__name__}'s lifter {self.views}")

    def view_input(self, batch: dict, key: str) -> torch.Tensor:
        """batch[key], an image or map field, checked against the stage's views (models.check_views): InputError
        naming both shapes for a mono batch given to a stereo stage, a stereo one to a mono stage or one of
        another view count."""
        return check_views(batch[key], self.views, f"{type(self).__name__}(views={self.views}) batch[{key!r}]")

    # -- metrics --------------------------------------------------------------------------------
    def _update_pose(self, metric: PoseMetrics, pose: torch.Tensor, batch: dict) -> None:
        """PoseMetrics on the samples / joints with 3D (pose3d_mask x has_3d)."""
        mask = batch["pose3d_mask"] * batch["has_3d"].to(batch["pose3d_mask"].dtype)[:, None]
        action = batch.get("action")
        if action is None:
            action = torch.full(pose.shape[:1], -1, dtype=torch.long, device=pose.device)
        metric.update(pose, batch["pose3d"], mask, action)

    def add_pck(self, threshold: float) -> None:
        """val_pck / test_pck (PCK at threshold x image_size px), and with views > 1 val_pck_views /
        test_pck_views (one PCK per view)."""
        for prefix in ("val", "test"):
            setattr(self, f"{prefix}_pck", PCK(threshold, self.image_size))
            if self.views > 1:
                setattr(self, f"{prefix}_pck_views",
                        torch.nn.ModuleList(PCK(threshold, self.image_size) for _ in range(self.views)))

    def _update_pck(self, prefix: str, heatmaps: torch.Tensor, batch: dict) -> None:
        """`<prefix>_pck` (and per view `<prefix>_pck_views`) of the heatmap argmax (sub-pixel), in model-input
        pixels, over the labelled joints in view; heatmaps (B, K, h, h) or (B, V, K, h, h)."""
        xy, _ = self.codec.decode(heatmaps.detach().float())
        kp2d = batch["kp2d"]
        weight = batch["joint_weight"] * self.codec.in_view(kp2d).to(batch["joint_weight"].dtype)
        getattr(self, f"{prefix}_pck").update(xy.flatten(0, -3), kp2d.flatten(0, -3), weight.flatten(0, -2))
        for v, metric in enumerate(getattr(self, f"{prefix}_pck_views", ())):
            metric.update(xy[:, v], kp2d[:, v], weight[:, v])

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
        for v, metric in enumerate(getattr(self, f"{prefix}_pck_views", ())):
            value = metric.compute()["pck"]
            self.log(f"{prefix}/pck_view{v}", value.float(), sync_dist=False)
            results[f"pck_view{v}"] = value.item()
            metric.reset()
        return results

    def on_validation_epoch_end(self) -> None:
        self._epoch_metrics("val")

    def on_test_epoch_end(self) -> None:
        self.last_test_results = self._epoch_metrics("test")

    def _log_losses(self, prefix: str, loss: torch.Tensor, parts: dict[str, torch.Tensor], batch_size: int) -> None:
        """train: logged per step; val / test: accumulated in `<prefix>_losses`, logged at epoch end. train/loss
        goes to the progress bar only when there is one: Lightning turns progress-bar values into Python numbers
        after every step (a host-device sync), whatever the bar's refresh rate."""
        if prefix != "train":
            getattr(self, f"{prefix}_losses").update({"loss": loss, **parts}, batch_size)
            return
        self.log("train/loss", loss.detach(), prog_bar=self.trainer.progress_bar_callback is not None,
                 batch_size=batch_size)
        for name, value in parts.items():
            self.log(f"train/{name}", value, batch_size=batch_size)

    # -- steps ----------------------------------------------------------------------------------
    def forward(self, batch: dict, reconstruct: bool = True) -> StageOutput:
        raise NotImplementedError

    def loss(self, batch: dict, out: StageOutput) -> tuple[torch.Tensor, dict]:
        raise NotImplementedError

    def update_metrics(self, prefix: str, batch: dict, out: StageOutput) -> None:
        raise NotImplementedError

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        out = self(batch)
        loss, parts = self.loss(batch, out)
        self._log_losses("train", loss, parts, out.batch_size)
        return loss

    def _eval_step(self, prefix: str, batch: dict) -> StageOutput:
        out = self(batch)
        loss, parts = self.loss(batch, out)
        self._log_losses(prefix, loss, parts, out.batch_size)
        self.update_metrics(prefix, batch, out)
        return out

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step("val", batch)

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step("test", batch)

    def predict_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> StageOutput:
        """The forward outputs without the heatmap reconstruction, float32 on the CPU."""
        return self(batch, reconstruct=False).detached()


def read_init_weights(argument: str, path: str, load: Callable[[str], Any]) -> Any:
    """load(path) for the stage's init argument `argument` (a checkpoint file); a missing file is a
    FileNotFoundError naming the argument, which `egopose fit` prints as one line."""
    try:
        return load(path)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"model.init_args.{argument}: {e} (train that stage first, or give its "
                                "checkpoint)") from None
