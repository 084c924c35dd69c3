"""A callback for the SLURM requeue test: at one training step it sends the process the signal SLURM
sends before a job's time limit (`#SBATCH --signal=SIGUSR1@90`)."""

from __future__ import annotations

import os
import signal

import lightning as L


class SignalAtStep(L.Callback):
    def __init__(self, step: int, signal_name: str = "SIGUSR1"):
        self.step, self.signum, self.sent = step, signal.Signals[signal_name], False

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step == self.step and not self.sent:
            self.sent = True
            os.kill(os.getpid(), self.signum)
