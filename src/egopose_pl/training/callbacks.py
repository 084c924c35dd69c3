"""Training-time callbacks a config can name: StepTimer (ms per step), WarmupEMA (weight averaging with a warm-up),
ChannelsLast (memory format), CompileNetworks (torch.compile). See docs/training.md.
"""

from __future__ import annotations

import functools
import time

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import WeightAveraging

from ..errors import InputError


class StepTimer(pl.Callback):
    """Wall time of the training steps after the first `warmup` up to `max_steps` (`seconds`, `steps`), the
    device synchronised at both ends; stopped before the checkpoint callbacks' save at max_steps
    (benchmarks/training.py)."""

    def __init__(self, warmup: int = 0):
        self.warmup, self.start, self.seconds, self.steps = warmup, None, None, 0

    @staticmethod
    def _now(device: torch.device) -> float:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter()

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch, batch_idx) -> None:
        if self.start is None and trainer.global_step == self.warmup:
            self.start = self._now(pl_module.device)

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, *args) -> None:
        if self.start is not None and self.seconds is None and trainer.global_step == trainer.max_steps:
            self.seconds = self._now(pl_module.device) - self.start
            self.steps = trainer.global_step - self.warmup


def warmup_ema_step(averaged: torch.Tensor, current: torch.Tensor, num_averaged: torch.Tensor,
                    decay: float) -> torch.Tensor:
    """One exponential-moving-average update of a weight or buffer after `num_averaged` earlier updates, with
    the decay warmed up as min(decay, (1 + n) / (10 + n)) (the num_updates rule of TensorFlow's
    ExponentialMovingAverage): early weights fade fast and a short run stays near its current weights. Tensor
    arithmetic only (no host sync)."""
    d = torch.clamp((1.0 + num_averaged) / (10.0 + num_averaged), max=decay)
    return averaged + (current - averaged) * (1.0 - d)


class WarmupEMA(WeightAveraging):
    """Lightning's weight averaging with warmup_ema_step after every optimiser step, BatchNorm statistics
    included: validation, the checkpoints' state_dict (what EndToEnd and `egopose heatmaps` read; the raw
    weights sit under current_model_state, from which a resumed fit continues) and the end of training use
    the average. Lightning's EMAWeightAveraging has no warmup: from step 0 its average keeps the
    initialisation for ~1 / (1 - decay) steps, and started later a shorter run keeps the initial weights.
    Add it with `--trainer.callbacks+=egopose_pl.callbacks.WarmupEMA`; tried on the demo's heatmap stage and not
    adopted (results/demo.md)."""

    def __init__(self, decay: float = 0.999):
        super().__init__(avg_fn=functools.partial(warmup_ema_step, decay=decay))


class ChannelsLast(pl.Callback):
    """The model's 4-D weights in channels-last memory, set at setup (before the optimiser and DDP see them): the
    loaders' images are channels-last (data/batch.py), so cuDNN runs NHWC convolutions (tensor cores under
    bf16) without a layout conversion at every layer. The GPU configs list it; results do not depend on it."""

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        pl_module.to(memory_format=torch.channels_last)


COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")  # torch.compile's


class CompileNetworks(pl.Callback):
    """torch.compile for the stage's networks (`heatmap_net`, `lifter`, where the stage has them), at setup (before
    the optimiser and DDP see them): nn.Module.compile in place, so parameter names, checkpoints and every hook stay
    as they are; the losses, metrics and data path stay eager. `mode`, `dynamic` (None: recompile once when a shape
    changes, e.g. the last, shorter evaluation batch) and `backend` are torch.compile's ("aot_eager" traces without
    generating code: a quick check that a network compiles). The first steps pay the compilation (a minute on a
    CPU); worth it on a GPU at paper size. Dropout masks come from the compiled kernels' own random stream, so a
    compiled run is not the eager run's to the bit. Add it with
    `--trainer.callbacks+=egopose_pl.callbacks.CompileNetworks`."""

    NETWORKS = ("heatmap_net", "lifter")

    def __init__(self, mode: str = "default", dynamic: bool | None = None, backend: str = "inductor"):
        if mode not in COMPILE_MODES:
            raise InputError(f"CompileNetworks mode {mode!r}: one of {', '.join(COMPILE_MODES)}")
        if backend not in torch.compiler.list_backends(exclude_tags=()):
            raise InputError(f"CompileNetworks backend {backend!r}: one of "
                             f"{', '.join(torch.compiler.list_backends(exclude_tags=()))}")
        self.mode, self.dynamic, self.backend = mode, dynamic, backend
        self.compiled: list[str] = []

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        for name in self.NETWORKS:
            network = getattr(pl_module, name, None)
            if isinstance(network, torch.nn.Module) and name not in self.compiled:
                # torch.compile accepts no mode with a backend other than inductor
                options = dict(mode=self.mode) if self.backend == "inductor" else {}
                network.compile(backend=self.backend, dynamic=self.dynamic, **options)
                self.compiled.append(name)
