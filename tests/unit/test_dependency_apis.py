"""The dependency internals the package still relies on, checked directly so that a torch or Lightning release
that changes them fails here, by name, rather than in a resume or a DataLoader worker: torch's shared-memory
storage call (data/batching.py shared_empty), a DataLoader iterator's `_shutdown_workers` and the persistent one's
`_iterator` (data/streams.py WorkerLoader), the loop state PeriodicCheckpoint edits in the checkpoints it
saves and LightningCLI's _instantiate_trainer and _parse_ckpt_path hooks (cli/lightning.py). The rest goes through
public APIs: RunCSVLogger (Logger), BestCheckpoint / PeriodicCheckpoint (ModelCheckpoint arguments,
format_checkpoint_name, trainer.save_checkpoint)."""

from __future__ import annotations

import csv
import inspect

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from egopose_pl.training.checkpoints import BestCheckpoint, PeriodicCheckpoint
from egopose_pl.training.csv_logger import RunCSVLogger


def test_torch_typed_storage_new_shared_allocates_in_shared_memory():
    elem = torch.empty(0, dtype=torch.float32)
    assert "size" in inspect.signature(elem._typed_storage()._new_shared).parameters
    tensor = elem.new(elem._typed_storage()._new_shared(24)).view(2, 3, 4)
    assert tensor.shape == (2, 3, 4) and tensor.dtype == torch.float32 and tensor.is_shared()
    tensor.fill_(1.5)
    assert float(tensor.sum()) == 36.0


class _Endless(torch.utils.data.IterableDataset):
    def __iter__(self):
        n = 0
        while True:
            yield torch.tensor(n)
            n += 1


def test_dataloader_shutdown_workers_ends_them_and_persistent_ones_sit_in_iterator():
    loader = torch.utils.data.DataLoader(_Endless(), batch_size=None, num_workers=1, persistent_workers=True)
    iterator = iter(loader)
    next(iterator)
    assert loader._iterator is iterator
    (worker,) = iterator._workers
    assert worker.is_alive()
    iterator._shutdown_workers()
    assert not worker.is_alive()


class _Tiny(pl.LightningModule):
    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)

    def training_step(self, batch, batch_idx):
        return self.layer(batch).pow(2).mean()

    def validation_step(self, batch, batch_idx):
        self.log("val/score", -self.layer(batch).pow(2).mean())

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)

    def train_dataloader(self):
        return torch.utils.data.DataLoader(torch.randn(6, 2), batch_size=2)

    def val_dataloader(self):
        return torch.utils.data.DataLoader(torch.randn(4, 2), batch_size=2)


def _fit(root, max_steps: int, ckpt_path=None, max_epochs: int = -1) -> tuple[pl.Trainer, PeriodicCheckpoint]:
    periodic = PeriodicCheckpoint(every_n_train_steps=2)
    trainer = pl.Trainer(default_root_dir=root, max_steps=max_steps, max_epochs=max_epochs, accelerator="cpu",
                         logger=RunCSVLogger(root, flush_every_n_steps=1), enable_progress_bar=False,
                         enable_model_summary=False, log_every_n_steps=1,
                         callbacks=[BestCheckpoint("val/score", "max"), periodic])
    trainer.fit(_Tiny(), ckpt_path=ckpt_path)
    return trainer, periodic


def test_periodic_checkpoint_finds_the_loop_state_it_edits_and_resumes_exactly(tmp_path):
    """An epoch (3 batches) ends at step 3: last.ckpt holds the epoch as finished (Lightning's loop-state layout
    that on_save_checkpoint edits); resumed with max_epochs 2 it runs exactly one more epoch (plain Lightning
    counted an empty one and stopped at step 3, #19617); resumed with max_steps 7 the stop mid-epoch is saved.
    best.ckpt follows the monitor and mode given at construction; metrics.csv keeps every run's rows."""
    trainer, periodic = _fit(tmp_path, max_steps=3)
    last = tmp_path / "checkpoints" / "last.ckpt"
    assert periodic.last_model_path == str(last) and last.is_file()
    state = torch.load(last, weights_only=True)
    loops = state["loops"]["fit_loop"]
    assert loops["epoch_progress"]["total"]["completed"] == loops["epoch_progress"]["total"]["processed"] == 1
    batches = loops["epoch_loop.batch_progress"]
    assert batches["current"] == dict.fromkeys(batches["current"], 0) and batches["is_last_batch"] is False
    assert state["global_step"] == 3 and periodic.state_key in state["callbacks"]
    assert _fit(tmp_path, max_steps=-1, max_epochs=2, ckpt_path="last")[0].global_step == 6
    trainer, _ = _fit(tmp_path, max_steps=7, ckpt_path="last")
    assert trainer.global_step == 7 and torch.load(last, weights_only=True)["global_step"] == 7
    with (tmp_path / "metrics.csv").open(newline="") as f:
        scores = [float(r["val/score"]) for r in csv.DictReader(f) if r.get("val/score")]
    assert len(scores) == 2  # the validations of the first two runs, both kept in one file
    best = next(c for c in trainer.callbacks if isinstance(c, BestCheckpoint))
    assert (best.monitor, best.mode) == ("val/score", "max") and best.best_model_path.endswith("best.ckpt")
    assert float(best.best_model_score) == max(scores)


def test_model_checkpoint_arguments_and_hooks_used_are_public():
    params = inspect.signature(ModelCheckpoint.__init__).parameters
    for name in ("dirpath", "filename", "monitor", "mode", "save_top_k", "save_last", "every_n_train_steps",
                 "auto_insert_metric_name", "enable_version_counter"):
        assert name in params, name
    assert "filename" in inspect.signature(ModelCheckpoint.format_checkpoint_name).parameters
    assert ModelCheckpoint.CHECKPOINT_NAME_LAST == "last"


def test_lightning_cli_instantiate_trainer_hook_keeps_its_signature_and_role():
    """EgoPoseCLI overrides LightningCLI._instantiate_trainer(config, callbacks) to add its loggers, checkpoint
    callbacks and checkpoint IO; the public instantiate_trainer must still hand the configured trainer arguments
    and callbacks to it."""
    from lightning.pytorch.cli import LightningCLI

    assert list(inspect.signature(LightningCLI._instantiate_trainer).parameters) == ["self", "config", "callbacks"]
    assert "self._instantiate_trainer(trainer_config, extra_callbacks)" in inspect.getsource(
        LightningCLI.instantiate_trainer)


def test_lightning_cli_parse_ckpt_path_hook_runs_between_parsing_and_instantiation():
    """EgoPoseCLI overrides LightningCLI._parse_ckpt_path() (the resume point under SLURM, a memory-mapped read,
    the stage check, the hyper-parameter merge): LightningCLI.__init__ must still call it after parse_arguments
    and before instantiate_classes, and its own must still merge `hyper_parameters` as `{subcommand: {"model":
    ...}}` through parser.parse_object (what the override does)."""
    from lightning.pytorch.cli import LightningCLI

    assert list(inspect.signature(LightningCLI._parse_ckpt_path).parameters) == ["self"]
    init = inspect.getsource(LightningCLI.__init__)
    assert init.index("self.parse_arguments(") < init.index("self._parse_ckpt_path()") < init.index(
        "self.instantiate_classes()")
    own = inspect.getsource(LightningCLI._parse_ckpt_path)
    assert '"hyper_parameters"' in own and "_class_path" in own and "self.parser.parse_object(hparams" in own
