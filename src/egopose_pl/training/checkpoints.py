"""Reading checkpoints safely: torch.load(weights_only=True) explicitly (so TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD
does not turn it off), no pickled classes; every error is one line naming the file.

Stages record their class name in `checkpoint["egopose_stage"]` (stages/base.py) and their init arguments as
plain values (`hyper_parameters`), so a stage (stages.load_stage) or one of its networks (inference/model.py) is
rebuilt from a checkpoint without unpickling anything but tensors and plain containers.
"""

from __future__ import annotations

import collections
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities.exceptions import SIGTERMException

from ..errors import InputError

STAGE_KEY = "egopose_stage"


def _safe_types() -> list:
    """Types beyond torch's default weights-only allowlist that a Lightning checkpoint may hold: Lightning's
    AttributeDict (hyper-parameters saved by older versions / other paths) and defaultdict (loop state)."""
    from lightning.fabric.utilities.data import AttributeDict

    return [AttributeDict, collections.defaultdict]


def _why(error: Exception) -> str:
    """The one line of a torch.load error that says why (a weights-only load: the refused global)."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    refused = [line for line in lines if "GLOBAL" in line]
    return (refused or lines or [f"{type(error).__name__} (a truncated file?)"])[0]


def load_checkpoint(path: str | Path, metadata_only: bool = False) -> dict:
    """torch.load(path, weights_only=True) on CPU with Lightning's AttributeDict allow-listed.

    Raises FileNotFoundError / InputError naming the file when it is missing, empty, refused by the
    weights-only unpickler, not a checkpoint dict, or holding non-finite weights (a diverged run: test, evaluate,
    infer and export would crash in the Procrustes SVD or write NaN poses). `metadata_only`: the tensors are
    memory-mapped, not read, and not checked (global step, stage and hyper-parameters of a 570 MB file in
    milliseconds: every rank of a job reads them).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: cannot read as a weights-only checkpoint: an empty file")
    try:
        with torch.serialization.safe_globals(_safe_types()):
            ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=metadata_only)
    except Exception as e:  # unpickling errors name the refused global; keep the file in the message
        raise InputError(f"{path}: cannot read as a weights-only checkpoint: {_why(e)}") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise InputError(f"{path}: not a Lightning checkpoint (no 'state_dict' entry)")
    if metadata_only:
        return ckpt
    for name, value in ckpt["state_dict"].items():
        if torch.is_tensor(value) and value.is_floating_point() and not torch.isfinite(value).all():
            bad = int((~torch.isfinite(value)).sum())
            raise InputError(f"{path}: non-finite weights in {name} ({bad} of {value.numel()} values NaN or inf): "
                             "a diverged run; use an earlier checkpoint")
    return ckpt


def check_stage(path: str | Path, saved: str | None, expected: Sequence[str]) -> None:
    """InputError naming the file and both classes unless `saved` (a checkpoint's STAGE_KEY) is in `expected`."""
    if saved not in expected:
        raise InputError(f"{path}: checkpoint of {saved or 'no egopose stage'}, expected {' or '.join(expected)}")


def saved_stage(ckpt: dict) -> tuple[str | None, dict[str, Any]]:
    """(stage class name, init arguments) recorded in a checkpoint of an egopose stage. The arguments are
    plain values (argument groups as dicts); LightningCLI's `_class_path` / `_instantiator` entries dropped."""
    hparams = {k: v for k, v in ckpt.get("hyper_parameters", {}).items() if not k.startswith("_")}
    return ckpt.get(STAGE_KEY), hparams


def newest_checkpoint(root: str | Path) -> tuple[Path, int] | None:
    """(path, global step) of the run directory's newest complete checkpoint to resume from: the highest global
    step of `hpc_ckpt_*.ckpt` (SLURM requeue / preemption saves) and `checkpoints/last.ckpt` (periodic saves), the
    later file on a tie; None when there is none. A file that cannot be read (a save cut short) is skipped with a
    line on stderr naming it."""
    root = Path(root)
    found = []
    for path in [*root.glob("hpc_ckpt_*.ckpt"), root / "checkpoints" / "last.ckpt"]:
        if not path.is_file():
            continue
        try:
            step = load_checkpoint(path, metadata_only=True).get("global_step")
        except InputError as e:
            print(f"egopose: skipped as a resume point: {e}", file=sys.stderr)
            continue
        if isinstance(step, int):
            found.append((step, path.stat().st_mtime, path))
    if not found:
        return None
    step, _, path = max(found)
    return path, step


class BestCheckpoint(ModelCheckpoint):
    """`best.ckpt` by the stage's validation metric (`monitor`, `mode`: the stage's `monitor` attribute, read by
    EgoPoseCLI when it builds the trainer)."""

    def __init__(self, monitor: str = "val/loss", mode: str = "min", dirpath: str | None = None):
        super().__init__(dirpath=dirpath, filename="best", monitor=monitor, mode=mode, save_top_k=1,
                         auto_insert_metric_name=False, enable_version_counter=False)


class PeriodicCheckpoint(ModelCheckpoint):
    """`last.ckpt` every `every_n_train_steps` steps, at the end of each epoch and where `max_steps` stops a run
    mid-epoch (for --ckpt_path last); where no save happened, at the end of training.

    An epoch-end checkpoint is saved as a finished epoch (epoch counted complete, no batch of the next one run):
    Lightning reads the state of its on_train_epoch_end hook as an epoch to replay when the resumed run sets
    max_steps, and counted an extra empty epoch (Lightning-AI/pytorch-lightning#19617). A max_steps stop
    mid-epoch is saved at its last batch (as a SIGTERM stop is), not as a finished epoch.

    Every save is `trainer.save_checkpoint` here: the ModelCheckpoint base (save_top_k=0, save_last=False) saves
    nothing itself; it names the file, keeps `last_model_path` in the callback state, lets `--ckpt_path last`
    find the file, and keys its state by every_n_train_steps (state_key) as before."""

    def __init__(self, every_n_train_steps: int = 500, dirpath: str | None = None):
        super().__init__(dirpath=dirpath, every_n_train_steps=every_n_train_steps, save_top_k=0, save_last=False,
                         enable_version_counter=False)
        self.every = every_n_train_steps
        self._saved_step = 0  # global step of the last save (none at step 0, as ModelCheckpoint)
        self._saved = False  # whether this run saved at all
        self._epoch_end = False

    def _save(self, trainer: Trainer) -> None:
        self.last_model_path = self.format_checkpoint_name({}, self.CHECKPOINT_NAME_LAST)  # before: it is saved state
        trainer.save_checkpoint(self.last_model_path, weights_only=False)  # full: optimiser and loops, to resume
        self._saved_step, self._saved = trainer.global_step, True
        if trainer.is_global_zero:
            for logger in trainer.loggers:
                logger.after_save_checkpoint(self)

    def on_train_batch_end(self, trainer: Trainer, pl_module: LightningModule, *args) -> None:
        step = trainer.global_step
        if step == self._saved_step or trainer.fast_dev_run or trainer.sanity_checking:
            return
        stopping_mid_epoch = step == trainer.max_steps and not trainer.fit_loop.epoch_loop.batch_progress.is_last_batch
        if (self.every > 0 and step % self.every == 0) or stopping_mid_epoch:
            self._save(trainer)

    def on_train_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.fit_loop.epoch_loop.batch_progress.is_last_batch:
            self._epoch_end = True
            try:
                self._save(trainer)
            finally:
                self._epoch_end = False

    def on_train_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not self._saved:
            self._save(trainer)

    def on_exception(self, trainer: Trainer, pl_module: LightningModule, exception: BaseException) -> None:
        """SIGTERM outside SLURM (Lightning stops at the next step boundary): last.ckpt at that step, so
        `--ckpt_path last` goes on from where it stopped. One process only: under torchrun-style DDP the ranks
        may stop at different steps and a save (a collective) could hang; under SLURM SlurmRequeue saves."""
        if (isinstance(exception, SIGTERMException) and trainer.world_size == 1 and trainer.training
                and trainer.global_step != self._saved_step):
            self._save(trainer)

    def on_save_checkpoint(self, trainer: Trainer, pl_module: LightningModule, checkpoint: dict) -> None:
        if self._epoch_end:
            loops = checkpoint["loops"]["fit_loop"]
            for counts in loops["epoch_progress"].values():
                counts["completed"] = counts["processed"]
            batches = loops["epoch_loop.batch_progress"]
            batches["current"] = dict.fromkeys(batches["current"], 0)
            batches["is_last_batch"] = False


class WeightsOnlyCheckpointIO(TorchCheckpointIO):
    """The Trainer's checkpoint reads (--ckpt_path FILE, last, hpc) through checkpoints.load_checkpoint."""

    def load_checkpoint(self, path, map_location=None, weights_only=None) -> dict:
        return load_checkpoint(path)
