"""Resume points and the SLURM requeue callback (training/checkpoints.py newest_checkpoint, training/slurm.py):
which checkpoint of a run directory a requeued job goes on from, and at which step the ranks agree to stop."""

from __future__ import annotations

import os
import signal

import lightning.pytorch as pl
import pytest
import torch

from egopose_pl.models import LifterConfig
from egopose_pl.stages import LiftingStage
from egopose_pl.training.checkpoints import newest_checkpoint
from egopose_pl.training.slurm import Requeued, SlurmRequeue, resume_point

from helpers.stage_batches import loader, make_batch


def fake_checkpoint(path, step: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": {"w": torch.zeros(2)}, "global_step": step}, path)


def test_newest_checkpoint_is_the_highest_step_of_hpc_and_last(tmp_path, capsys):
    assert newest_checkpoint(tmp_path) is None and newest_checkpoint(tmp_path / "missing") is None
    fake_checkpoint(tmp_path / "hpc_ckpt_1.ckpt", 30)
    fake_checkpoint(tmp_path / "checkpoints/last.ckpt", 40)
    fake_checkpoint(tmp_path / "checkpoints/best.ckpt", 50)  # never a resume point: an older state's weights
    assert newest_checkpoint(tmp_path) == (tmp_path / "checkpoints/last.ckpt", 40)
    fake_checkpoint(tmp_path / "hpc_ckpt_2.ckpt", 45)
    assert newest_checkpoint(tmp_path) == (tmp_path / "hpc_ckpt_2.ckpt", 45)
    data = (tmp_path / "hpc_ckpt_2.ckpt").read_bytes()
    (tmp_path / "hpc_ckpt_3.ckpt").write_bytes(data[: len(data) // 2])  # a save cut short by SIGKILL
    assert newest_checkpoint(tmp_path) == (tmp_path / "hpc_ckpt_2.ckpt", 45)
    assert f"skipped as a resume point: {tmp_path / 'hpc_ckpt_3.ckpt'}" in capsys.readouterr().err


def test_resume_point_says_what_a_requeued_job_does(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SLURM_JOB_ID", "77")
    monkeypatch.setenv("SLURM_RESTART_COUNT", "2")
    monkeypatch.setenv("SLURM_PROCID", "0")
    assert resume_point(tmp_path) is None
    assert "SLURM job 77 (restart 2): no checkpoint in" in capsys.readouterr().err
    fake_checkpoint(tmp_path / "hpc_ckpt_1.ckpt", 12)
    assert resume_point(tmp_path) == str(tmp_path / "hpc_ckpt_1.ckpt")
    assert f"resuming from {tmp_path / 'hpc_ckpt_1.ckpt'} (step 12)" in capsys.readouterr().err
    monkeypatch.setenv("SLURM_PROCID", "1")  # the other ranks pick the same file silently
    assert resume_point(tmp_path) == str(tmp_path / "hpc_ckpt_1.ckpt") and capsys.readouterr().err == ""


class SignalAt(pl.Callback):
    def __init__(self, step: int, signum: int):
        self.step, self.signum = step, signum

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step == self.step:
            os.kill(os.getpid(), self.signum)


@pytest.mark.parametrize(("signum", "exit_code"), [(signal.SIGTERM, 143), (signal.SIGUSR1, 0)])
def test_the_flag_is_read_every_k_steps_and_stops_there(signum, exit_code, tmp_path, monkeypatch):
    """Signalled after step 5, checked every 4 steps: hpc_ckpt_1.ckpt saved at step 8 and Requeued raised there
    (SIGUSR1 also runs `scontrol requeue`: not on PATH here, so the message says how to go on instead)."""
    monkeypatch.setenv("SLURM_JOB_ID", "5")
    monkeypatch.setenv("PATH", str(tmp_path))  # no scontrol
    trainer = pl.Trainer(accelerator="cpu", devices=1, max_steps=20, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                         default_root_dir=tmp_path, callbacks=[SignalAt(5, signum), SlurmRequeue(4)])
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Requeued) as stopped:
        trainer.fit(LiftingStage(image_size=64, lifter=LifterConfig(hidden=32)),
                    loader([make_batch(2, seed=i) for i in range(20)]))
    assert stopped.value.exit_code == exit_code
    assert f"saved {tmp_path / 'hpc_ckpt_1.ckpt'} at step 8" in str(stopped.value)
    if signum == signal.SIGUSR1:
        assert "`scontrol requeue 5` failed: submit the job again with the same run directory" in str(stopped.value)
    assert torch.load(tmp_path / "hpc_ckpt_1.ckpt", weights_only=True, mmap=True)["global_step"] == 8
    assert signal.getsignal(signal.SIGTERM) == before  # Lightning's teardown puts back what it found


def test_check_every_n_steps_must_be_positive():
    with pytest.raises(ValueError, match="check_every_n_steps must be >= 1"):
        SlurmRequeue(0)
