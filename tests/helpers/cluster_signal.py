"""A callback for the SLURM requeue tests: after one training step it sends the signal SLURM sends before a job's
time limit (`#SBATCH --signal=SIGUSR1@90`), on preemption (SIGTERM) or what a node failure amounts to (SIGKILL):
to this process, or with group=True from rank 0 to the whole process group (every rank and DataLoader worker of
the job, as SLURM does); with mid_step=True inside the next step instead (after its backward, before the optimiser
step)."""

from __future__ import annotations

import os
import signal

import lightning as L


class SignalAtStep(L.Callback):
    def __init__(self, step: int, signal_name: str = "SIGUSR1", group: bool = False, mid_step: bool = False):
        self.step, self.signum, self.group, self.sent = step, signal.Signals[signal_name], group, False
        self.mid_step = mid_step

    def on_before_optimizer_step(self, trainer, pl_module, optimizer) -> None:
        if self.mid_step:
            self._send(trainer)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if not self.mid_step:
            self._send(trainer)

    def _send(self, trainer) -> None:
        if trainer.global_step == self.step and not self.sent:
            self.sent = True
            if not self.group:
                os.kill(os.getpid(), self.signum)
            elif trainer.is_global_zero:
                os.killpg(os.getpgrp(), self.signum)
