"""What GPU and multi-rank runs rely on, checked on a CPU: per-device constants usable for backward, the pose
decoder in float32 under autocast, channels-last weights, BatchNorm buffers broadcast from rank 0, DataLoader
workers that ignore SLURM's requeue signal, pinned memory on CUDA only, batches_per_epoch split over ranks, the
uneven evaluation split warning, and the paper configs' GPU settings."""

from __future__ import annotations

import signal
import warnings
from pathlib import Path

import pytest
import torch
import yaml
from torch.utils.data import DataLoader, IterableDataset

from egopose_pl.constants import device_constant
from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
from egopose_pl.models import HeatmapNetConfig, LifterConfig
from egopose_pl.models.losses import bone_vectors
from egopose_pl.stages import HeatmapStage
from egopose_pl.stages.base import broadcast_buffers

from helpers.stage_batches import loader, make_batch

CONF = Path(__file__).resolve().parents[2] / "conf"


def test_a_constant_first_made_in_inference_mode_serves_backward():
    """Validation (inference mode) may ask for the bone indices first; the training step saves them for backward."""
    device_constant.cache_clear()
    with torch.inference_mode():
        bone_vectors(torch.zeros(1, 16, 3))
    pose = torch.randn(2, 16, 3, requires_grad=True)
    bone_vectors(pose).square().sum().backward()
    assert pose.grad is not None
    assert device_constant((1, 2), torch.long, torch.device("cpu")) is \
        device_constant((1, 2), torch.long, torch.device("cpu"))


def test_pose_decoder_stays_float32_under_bf16_autocast():
    lifter = LifterConfig(hidden=64).build(7)
    heatmaps = torch.rand(2, 15, 7, 7)
    with torch.autocast("cpu", torch.bfloat16):
        z = lifter.encode(heatmaps)
        pose, recon = lifter(heatmaps)
    assert z.dtype == torch.bfloat16 and recon.dtype == torch.bfloat16 and pose.dtype == torch.float32
    torch.testing.assert_close(pose, lifter.pose_decoder(z.float()).view(-1, 16, 3))


def test_channels_last_callback_converts_the_weights_before_training(tmp_path):
    import lightning.pytorch as pl

    from egopose_pl.training.callbacks import ChannelsLast

    model = HeatmapStage(image_size=64, heatmap_net=HeatmapNetConfig(18, 32))
    trainer = pl.Trainer(accelerator="cpu", max_steps=1, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                         default_root_dir=tmp_path, callbacks=[ChannelsLast()])
    trainer.fit(model, loader([make_batch(2, 64)]))
    weight = model.heatmap_net.backbone[0].weight
    assert weight.is_contiguous(memory_format=torch.channels_last) and not weight.is_contiguous()
    assert trainer.optimizers[0].state[weight]["exp_avg"].is_contiguous(memory_format=torch.channels_last)


def _broadcast_worker(rank: int, port: int, out: str) -> None:
    torch.distributed.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    bn = torch.nn.BatchNorm2d(3)
    bn.running_mean.fill_(rank + 1.0)
    bn.num_batches_tracked.fill_(10 * (rank + 1))
    broadcast_buffers(bn)
    torch.save({"mean": bn.running_mean, "count": bn.num_batches_tracked}, f"{out}/{rank}.pt")
    torch.distributed.destroy_process_group()


def test_buffers_broadcast_from_rank_0(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    torch.multiprocessing.start_processes(_broadcast_worker, args=(port, str(tmp_path)), nprocs=2, join=True,
                                          start_method="fork")
    for rank in (0, 1):
        saved = torch.load(tmp_path / f"{rank}.pt")
        assert torch.equal(saved["mean"], torch.ones(3)) and int(saved["count"]) == 10
    broadcast_buffers(torch.nn.BatchNorm2d(3))  # outside DDP: nothing to do


class SignalProbe(IterableDataset):
    def __iter__(self):
        yield torch.tensor(signal.getsignal(signal.SIGUSR1) == signal.SIG_IGN)


def test_loader_workers_ignore_the_requeue_signal_and_pin_only_on_cuda():
    dm = EgoPoseDataModule(num_workers=1)
    kwargs = dm._loader_kwargs()
    assert kwargs["pin_memory"] is False  # no trainer: not a CUDA run
    assert [bool(x) for x in DataLoader(SignalProbe(), **kwargs)] == [True]
    assert signal.getsignal(signal.SIGUSR1) != signal.SIG_IGN  # the main process keeps its handler
    assert EgoPoseDataModule(num_workers=1, pin_memory=True)._loader_kwargs()["pin_memory"] is True


def test_batches_per_epoch_is_split_over_ranks_and_uneven_eval_splits_warn(make_fisheye_shards, monkeypatch):
    paths, _ = make_fisheye_shards("val", n_shards=3, per_shard=2, size=32)
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "2")
    dm = EgoPoseDataModule(val_sources=[SourceConfig("ego", paths)], batches_per_epoch=9, num_workers=1,
                           image_size=32)
    assert dm.rank_batches_per_epoch == 5  # ceil(9 / 2)
    with pytest.warns(UserWarning, match="3 evaluation shards over 2 rank"):
        dm.val_dataloader()
    monkeypatch.setenv("WORLD_SIZE", "3")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        dm.val_dataloader()  # 3 shards over 3 readers: even


@pytest.mark.parametrize("job", ["heatmap", "lifting", "end_to_end"])
def test_paper_configs_carry_the_gpu_defaults(job):
    cfg = yaml.safe_load((CONF / f"{job}.yaml").read_text())
    trainer = cfg["trainer"]
    assert trainer["benchmark"] is True and trainer["precision"] == "bf16-mixed"
    channels_last = "egopose_pl.callbacks.ChannelsLast" in [c["class_path"] for c in trainer["callbacks"]]
    assert channels_last == (job != "lifting")  # the pose-only lifter reads NCHW heatmaps, not images
    assert cfg["checkpoint_every_n_steps"] >= 5000
    cpu = yaml.safe_load((CONF / f"{job}_cpu.yaml").read_text())["trainer"]
    assert "benchmark" not in cpu and "precision" not in cpu
