"""The training step of every stage (normalisation, forward, loss, logging, backward, optimiser step) builds no
tensor from Python values and turns no tensor into a Python value: on a GPU each of those waits for the device
(a host-device sync). Syncs cannot be observed on a CPU, so the calls that cause them are intercepted instead:
torch.tensor / torch.as_tensor on data that is not already a tensor, and Tensor.item / tolist / __bool__ /
__int__ / __float__, when called from this package's own code (or, under a SLURM-like environment, Lightning's too),
and every torch.distributed collective called from Python."""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch

import egopose_pl
from egopose_pl.models import HeatmapNetConfig, LifterConfig
from egopose_pl.stages import EndToEnd, HeatmapStage, LiftingStage

from helpers.stage_batches import loader, make_batch

PACKAGE = str(Path(egopose_pl.__file__).parent)
S = 64


LIGHTNING = str(Path(pl.__file__).parents[1])  # lightning/ (pytorch and fabric)
COLLECTIVES = ("all_reduce", "broadcast", "all_gather", "barrier", "reduce", "all_gather_object",
               "broadcast_object_list", "gather", "scatter")


@contextlib.contextmanager
def host_syncs(packages: tuple[str, ...] = (PACKAGE,)):
    """Yields a list that collects 'function (file:line)' for every intercepted call made by code under
    `packages`, and for every torch.distributed collective wherever it is called from."""
    calls: list[str] = []

    def caller() -> str | None:
        frame = sys._getframe(2)  # the code that called the patched function
        name = frame.f_code.co_filename
        return f"{frame.f_code.co_name} ({name}:{frame.f_lineno})" if name.startswith(packages) else None

    def factory(name, original):
        def patched(data, *args, **kwargs):
            where = None if torch.is_tensor(data) else caller()
            if where:
                calls.append(f"torch.{name} <- {where}")
            return original(data, *args, **kwargs)
        return patched

    def method(name, original):
        def patched(self, *args, **kwargs):
            where = caller()
            if where:
                calls.append(f"Tensor.{name} <- {where}")
            return original(self, *args, **kwargs)
        return patched

    def collective(name, original):
        def patched(*args, **kwargs):
            frame = sys._getframe(1)
            calls.append(f"torch.distributed.{name} <- {frame.f_code.co_name} ({frame.f_code.co_filename}:"
                         f"{frame.f_lineno})")
            return original(*args, **kwargs)
        return patched

    owners = {"torch": torch, "Tensor": torch.Tensor, "dist": torch.distributed}
    saved = {("torch", n): getattr(torch, n) for n in ("tensor", "as_tensor")}
    saved.update({("Tensor", n): getattr(torch.Tensor, n) for n in ("item", "tolist", "__bool__", "__int__",
                                                                     "__float__")})
    saved.update({("dist", n): getattr(torch.distributed, n) for n in COLLECTIVES})
    wrap = {"torch": factory, "Tensor": method, "dist": collective}
    try:
        for (owner, name), original in saved.items():
            setattr(owners[owner], name, wrap[owner](name, original))
        yield calls
    finally:
        for (owner, name), original in saved.items():
            setattr(owners[owner], name, original)


class RecordSecondStep(pl.Callback):
    """Intercepts from the end of the first training step to the end of the second (the second batch's
    transfer hook, forward, loss, logging, backward and optimiser step, the other callbacks' batch-end hooks);
    the first fills per-device caches."""

    def __init__(self, packages: tuple[str, ...] = (PACKAGE,)):
        self.context, self.calls, self.packages = None, None, packages

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if batch_idx == 0:
            self.context = host_syncs(self.packages)
            self.calls = self.context.__enter__()
        elif self.context is not None:
            self.context.__exit__(None, None, None)
            self.context = None


def uint8_batch(seed: int) -> dict:
    batch = make_batch(2, S, seed=seed)
    batch["image"] = torch.randint(0, 256, (2, S, S, 3), dtype=torch.uint8).permute(0, 3, 1, 2)  # channels-last
    return batch


STAGES = {
    "heatmap": lambda: HeatmapStage(image_size=S, heatmap_net=HeatmapNetConfig(18, 32)),
    "lifting": lambda: LiftingStage(image_size=S, lifter=LifterConfig(hidden=64)),
    "lifting_stage1": lambda: LiftingStage(image_size=S, lifter=LifterConfig(hidden=64), heatmap_source="stage1",
                                           heatmap_net=HeatmapNetConfig(18, 32)),
    "end_to_end": lambda: EndToEnd(image_size=S, heatmap_net=HeatmapNetConfig(18, 32), lifter=LifterConfig(hidden=64)),
}


@pytest.mark.parametrize("name", sorted(STAGES))
def test_training_step_makes_no_host_sync(name, tmp_path):
    recorder = RecordSecondStep()
    trainer = pl.Trainer(accelerator="cpu", devices=1, max_steps=2, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                         limit_val_batches=0, default_root_dir=tmp_path, callbacks=[recorder])
    trainer.fit(STAGES[name](), loader([uint8_batch(0), uint8_batch(1)]))
    assert recorder.calls is not None and trainer.global_step == 2
    assert recorder.calls == [], "\n".join(recorder.calls)


SLURM_TASK = {"SLURM_JOB_ID": "7", "SLURM_JOB_NAME": "egopose", "SLURM_NTASKS": "1", "SLURM_NTASKS_PER_NODE": "1",
              "SLURM_PROCID": "0", "SLURM_LOCALID": "0", "SLURM_NODEID": "0", "SLURM_NODELIST": "127.0.0.1",
              "MASTER_ADDR": "127.0.0.1"}


def slurm_ddp_trainer(tmp_path, callbacks: list) -> pl.Trainer:
    """The trainer the CLI builds under srun (cli/lightning.py): SLURM environment without Lightning's requeue,
    SlurmRequeue, no progress bar, DDP (gloo, one rank: the process group and DDP wrapper exist), the CSV logger
    and the lr monitor."""
    from lightning.fabric.plugins.environments import SLURMEnvironment
    from lightning.pytorch.callbacks import LearningRateMonitor
    from lightning.pytorch.strategies import DDPStrategy

    from egopose_pl.training.csv_logger import RunCSVLogger
    from egopose_pl.training.slurm import SlurmRequeue

    return pl.Trainer(accelerator="cpu", devices=1, max_steps=2, logger=RunCSVLogger(tmp_path),
                      strategy=DDPStrategy(process_group_backend="gloo", forward_sync_buffers=False),
                      plugins=[SLURMEnvironment(auto_requeue=False)], enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                      limit_val_batches=0, default_root_dir=tmp_path,
                      callbacks=[*callbacks, SlurmRequeue(10), LearningRateMonitor(logging_interval="step")])


@pytest.mark.parametrize("name", sorted(STAGES))
def test_training_step_under_slurm_makes_no_host_sync_or_collective(name, tmp_path, monkeypatch):
    """What the CLI adds under srun (the requeue check every 10 steps, the logger, the lr monitor, DDP) and
    Lightning's own code in the step: no sync and no collective in a step that is not a check or log step. (At
    world size > 1 Lightning adds one broadcast of its SIGTERM flag per step, training_epoch_loop.py
    _broadcast_sigterm_tensor: not seen here, with one rank.)"""
    from helpers.cli import free_port

    for key, value in {**SLURM_TASK, "MASTER_PORT": str(free_port())}.items():
        monkeypatch.setenv(key, value)
    recorder = RecordSecondStep(packages=(PACKAGE, LIGHTNING))
    trainer = slurm_ddp_trainer(tmp_path, [recorder])
    try:
        trainer.fit(STAGES[name](), loader([uint8_batch(0), uint8_batch(1)]))
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    assert trainer.world_size == 1 and recorder.calls is not None and trainer.global_step == 2
    assert recorder.calls == [], "\n".join(recorder.calls)


def test_the_interception_sees_the_requeue_check(tmp_path, monkeypatch):
    """The check can fail: with the requeue flag read every step, step 2 makes an all-reduce and a host sync."""
    from egopose_pl.training.slurm import SlurmRequeue

    from helpers.cli import free_port

    for key, value in {**SLURM_TASK, "MASTER_PORT": str(free_port())}.items():
        monkeypatch.setenv(key, value)
    recorder = RecordSecondStep(packages=(PACKAGE, LIGHTNING))
    trainer = slurm_ddp_trainer(tmp_path, [recorder, SlurmRequeue(1)])
    try:
        trainer.fit(STAGES["lifting"](), loader([uint8_batch(0), uint8_batch(1)]))
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    seen = [c.split(" <- ")[0] for c in recorder.calls]
    assert "torch.distributed.all_reduce" in seen and "Tensor.tolist" in seen, recorder.calls


def test_the_interception_sees_a_sync_in_package_code():
    """The check can fail: code compiled as if it were in the package, turning values into tensors and back."""
    code = compile("x = torch.tensor([1.0, 2.0]); y = torch.as_tensor(x); z = float(x.sum()); w = bool(x.any())",
                   f"{PACKAGE}/example.py", "exec")
    with host_syncs() as calls:
        exec(code, {"torch": torch})
        torch.tensor([3.0])  # this test's own call is not the package's
    assert [c.split(" <- ")[0] for c in calls] == ["torch.tensor", "Tensor.__float__", "Tensor.__bool__"]


def test_the_device_half_of_augment_on_device_makes_no_host_sync():
    """data/device_augment.py finish_batch (warp, photometric parts, black mask, targets) on a stereo batch of the
    device path, every photometric part drawn."""
    import numpy as np

    from egopose_pl.data.augment import AugmentConfig, Photometric, PhotometricAugment
    from egopose_pl.data.batching import SampleTransform
    from egopose_pl.data.device_augment import finish_batch
    from egopose_pl.data.heatmaps import HeatmapCodec
    from egopose_pl.data.sources import SourceConfig

    from helpers.stereo import VIEWS, stereo_sample

    every = PhotometricAugment(color_prob=1.0, tint_prob=1.0, noise_prob=1.0, blur_prob=1.0, jpeg_prob=1.0)
    builder = SampleTransform(HeatmapCodec(S), augment=AugmentConfig(photometric=every), train=True, views=VIEWS,
                              augment_on="device").batch(2)
    rng, photometric = np.random.default_rng(0), Photometric(every, 0)
    for i in range(2):
        builder.add(stereo_sample(f"st{i}", i), SourceConfig("ue", ["unused"]), 0, rng, photometric)
    batch = builder.build()
    finish_batch(batch, HeatmapCodec(S))  # per-device caches
    with host_syncs() as calls:
        finish_batch(batch, HeatmapCodec(S))
    assert calls == [], "\n".join(calls)
