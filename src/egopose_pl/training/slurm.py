"""SLURM: SIGUSR1 (time limit) or SIGTERM (preemption) -> an hpc checkpoint at the same step on every rank, then
`scontrol requeue` for SIGUSR1 (SlurmRequeue); a requeued job resumes from the run directory's newest checkpoint
(cli/lightning.py). See docs/cluster.md.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import torch
from lightning.fabric.plugins.environments import SLURMEnvironment, TorchElasticEnvironment
from lightning.pytorch import Callback, LightningModule, Trainer

from .checkpoints import newest_checkpoint


class Requeued(Exception):
    """Raised on every rank at the same training step once the hpc checkpoint is saved (and for SIGUSR1 the job
    requeued); `exit_code` 0 after SIGUSR1, 143 after SIGTERM (the scheduler sees a stopped job)."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code


HPC_CHECKPOINT = re.compile(r"hpc_ckpt_(\d+)\.ckpt")  # the names Lightning's SLURM restore looks for (newest N)


class SlurmRequeue(Callback):
    """SLURM's requeue signal (`#SBATCH --signal=SIGUSR1@90`) or its preemption signal (SIGTERM, KillWait or the
    partition's GraceTime before SIGKILL) -> hpc checkpoint, `scontrol requeue` (SIGUSR1 only: SLURM requeues a
    preempted job itself), all ranks stop.

    The signal handlers only set a flag: SLURM signals every process of the job at once, and a rank may be inside
    a collective (the backward all-reduce) when it arrives, so nothing that talks to other ranks may run in it
    (Lightning's own handler saves a checkpoint there and hangs under DDP, Lightning-AI/pytorch-lightning #21406).
    Every `check_every_n_steps` global steps (and only then: no collective or host sync in the other steps) the
    ranks sum their flags in one all-reduce; when any rank was signalled, every rank saves
    `<default_root_dir>/hpc_ckpt_<N+1>.ckpt` (trainer.save_checkpoint, rank 0 writes) at that same step, rank 0
    removes the older hpc checkpoints and, for SIGUSR1, runs `scontrol requeue <job id>`, and every rank raises
    Requeued (no validation or epoch-end work after it). The signal's lead must cover `check_every_n_steps` steps
    and the save. DataLoader workers ignore both signals (datamodule.init_loader_worker). The CLI installs this
    with SLURMEnvironment(auto_requeue=False)."""

    def __init__(self, check_every_n_steps: int = 10, signum: int = signal.SIGUSR1):
        if check_every_n_steps < 1:
            raise ValueError(f"check_every_n_steps must be >= 1, got {check_every_n_steps}")
        self.every, self.signum = check_every_n_steps, signum
        self.requeue, self.stop, self._previous = False, False, None

    def _flag_requeue(self, signum, frame) -> None:
        self.requeue = True

    def _flag_stop(self, signum, frame) -> None:
        self.stop = True

    def setup(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        """From the start of `fit` (sanity check included: SIGUSR1's default action ends the process)."""
        if stage == "fit" and threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(self.signum, self._flag_requeue)

    def on_train_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        """SIGTERM from here on sets the flag instead of Lightning's handler (registered after setup, restored by
        the trainer's teardown), whose stop at the next step saves nothing and is not agreed between ranks."""
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._flag_stop)

    def teardown(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        if self._previous is not None:
            signal.signal(self.signum, self._previous)
            self._previous = None

    def on_train_batch_end(self, trainer: Trainer, pl_module: LightningModule, *args) -> None:
        if trainer.global_step % self.every:
            return
        flags = torch.tensor([float(self.requeue), float(self.stop)], device=pl_module.device)
        requeue, stop = (trainer.strategy.reduce(flags, reduce_op="sum") > 0).tolist()
        if not (requeue or stop):
            return
        path = save_hpc_checkpoint(trainer)
        step, why = trainer.global_step, "SIGUSR1 (time limit)" if requeue else "SIGTERM"
        if requeue:
            job = slurm_job_id()
            done = trainer.is_global_zero and requeue_slurm_job(job)
            raise Requeued(f"{why}: saved {path} at step {step}; " + (
                f"job {job} requeued, it resumes from there" if done or not trainer.is_global_zero else
                f"`scontrol requeue {job}` failed: submit the job again with the same run directory "
                f"({trainer.default_root_dir}); it resumes from its newest checkpoint"), exit_code=0)
        raise Requeued(f"{why}: saved {path} at step {step}; a requeued job (preemption) or a job submitted again "
                       f"with the same run directory resumes from it", exit_code=128 + signal.SIGTERM)


def save_hpc_checkpoint(trainer: Trainer) -> Path:
    """`<default_root_dir>/hpc_ckpt_<N+1>.ckpt` (full: optimiser and loops), the older hpc checkpoints removed."""
    root = Path(trainer.default_root_dir)
    older = sorted(root.glob("hpc_ckpt_*.ckpt")) if root.is_dir() else []
    numbers = [int(m[1]) for p in older if (m := HPC_CHECKPOINT.fullmatch(p.name))]
    path = root / f"hpc_ckpt_{max(numbers, default=0) + 1}.ckpt"
    trainer.save_checkpoint(path, weights_only=False)
    if trainer.is_global_zero:
        for old in older:
            old.unlink(missing_ok=True)
    return path


def slurm_job_id() -> str:
    """This job's id for scontrol: an array task as <array job>_<task>."""
    array = os.environ.get("SLURM_ARRAY_JOB_ID")
    return f"{array}_{os.environ['SLURM_ARRAY_TASK_ID']}" if array else os.environ["SLURM_JOB_ID"]


def requeue_slurm_job(job: str) -> bool:
    """`scontrol requeue <job>`; False (with the reason on stderr) when it failed."""
    try:
        done = subprocess.run(["scontrol", "requeue", job], check=False).returncode == 0
    except OSError as e:
        print(f"egopose: scontrol: {e}", file=sys.stderr)
        done = False
    return done


def resume_point(root: str | Path) -> str | None:
    """--ckpt_path of a `fit` under SLURM given none: the run directory's newest complete checkpoint (hpc or last;
    checkpoints.newest_checkpoint), so a requeued job, signalled or not (preemption, node failure), goes on from it
    and never starts from scratch over it; rank 0 says which on stderr."""
    found = newest_checkpoint(root)
    if os.environ.get("SLURM_PROCID", "0") == "0":
        job = f"SLURM job {os.environ.get('SLURM_JOB_ID', '?')} (restart {os.environ.get('SLURM_RESTART_COUNT', '0')})"
        print(f"egopose: {job}: " + (f"no checkpoint in {root}: training from the start" if found is None else
                                     f"resuming from {found[0]} (step {found[1]}), the newest checkpoint in {root}"),
              file=sys.stderr)
    return None if found is None else str(found[0])


def under_slurm() -> bool:
    """True when Lightning would take its cluster environment from SLURM (srun; torchrun inside SLURM wins)."""
    return SLURMEnvironment.detect() and not TorchElasticEnvironment.detect()
