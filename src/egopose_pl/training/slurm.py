"""SLURM: SIGUSR1 -> an hpc checkpoint at the same step on every rank, then `scontrol requeue` (SlurmRequeue).

See docs/cluster.md.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

from lightning.fabric.plugins.environments import SLURMEnvironment, TorchElasticEnvironment
from lightning.pytorch import Callback, LightningModule, Trainer


class Requeued(Exception):
    """Raised on every rank at the same training step once the hpc checkpoint is saved and the job requeued."""


HPC_CHECKPOINT = re.compile(r"hpc_ckpt_(\d+)\.ckpt")  # the names Lightning's SLURM restore looks for (newest N)


class SlurmRequeue(Callback):
    """SLURM's requeue signal (`#SBATCH --signal=SIGUSR1@90`) -> hpc checkpoint, `scontrol requeue`, all ranks stop.

    The signal handler only sets a flag: SLURM signals every process of the job at once, and a rank may be
    inside a collective (the backward all-reduce) when it arrives, so nothing that talks to other ranks may run
    in it (Lightning's own handler saves a checkpoint there and hangs under DDP, Lightning-AI/pytorch-lightning
    #21406). After each training batch the ranks reduce the flags (any signalled rank stops them all, at the
    same step); then every rank saves `<default_root_dir>/hpc_ckpt_<N+1>.ckpt` (trainer.save_checkpoint, rank 0
    writes), rank 0 removes the older hpc checkpoints and runs `scontrol requeue <job id>`, and every rank raises
    Requeued (no validation or epoch-end work after it). The requeued job resumes from the newest hpc checkpoint
    (Lightning's SLURM restore, when no --ckpt_path is given). DataLoader workers ignore the signal
    (datamodule.init_loader_worker). The CLI installs this with SLURMEnvironment(auto_requeue=False)."""

    def __init__(self, signum: int = signal.SIGUSR1):
        self.signum, self.requested, self._previous = signum, False, None

    def _flag(self, signum, frame) -> None:
        self.requested = True

    def setup(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        """From the start of `fit` (sanity check included: SIGUSR1's default action ends the process)."""
        if stage == "fit" and threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(self.signum, self._flag)

    def teardown(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        if self._previous is not None:
            signal.signal(self.signum, self._previous)
            self._previous = None

    def on_train_batch_end(self, trainer: Trainer, pl_module: LightningModule, *args) -> None:
        if not trainer.strategy.reduce_boolean_decision(self.requested, all=False):
            return
        root = Path(trainer.default_root_dir)
        older = sorted(root.glob("hpc_ckpt_*.ckpt")) if root.is_dir() else []
        numbers = [int(m[1]) for p in older if (m := HPC_CHECKPOINT.fullmatch(p.name))]
        path = root / f"hpc_ckpt_{max(numbers, default=0) + 1}.ckpt"
        trainer.save_checkpoint(path, weights_only=False)  # full: the requeued job resumes from it
        if trainer.is_global_zero:
            for old in older:
                old.unlink(missing_ok=True)
            requeue_slurm_job()
        raise Requeued(str(path))


def requeue_slurm_job() -> None:
    """`scontrol requeue` this job (an array task as <array job>_<task>); a failure is printed, not raised."""
    array = os.environ.get("SLURM_ARRAY_JOB_ID")
    job = f"{array}_{os.environ['SLURM_ARRAY_TASK_ID']}" if array else os.environ["SLURM_JOB_ID"]
    try:
        done = subprocess.run(["scontrol", "requeue", job], check=False).returncode == 0
    except OSError:
        done = False
    if not done:
        print(f"egopose: scontrol requeue {job} failed; resume by submitting the same job again", file=sys.stderr)


def under_slurm() -> bool:
    """True when Lightning would take its cluster environment from SLURM (srun; torchrun inside SLURM wins)."""
    return SLURMEnvironment.detect() and not TorchElasticEnvironment.detect()
