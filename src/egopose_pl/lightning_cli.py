"""`egopose fit | validate | test | predict`: LightningCLI wired to the stages and the datamodule.

- Configs are YAML files in conf/ parsed in `omegaconf+` mode: `${...}` interpolation sees later config
  files and command-line overrides.
- Every run writes into `trainer.default_root_dir` (default `runs/<job>`): config.yaml (resolved;
  overwritten on a SLURM requeue), TensorBoard events, metrics.csv (appended to by a resumed run or a
  later validate / test in the same directory), checkpoints/{best,last}.ckpt, figures and the test report.
- A missing shard pattern or checkpoint file, a wrong config key or a bad value, or bad input
  (errors.InputError: a bad sample, a source with no samples, an unreadable checkpoint or one of another
  stage) ends the command with one line on stderr (a config error adds a hint) and exit code 2. SIGTERM
  saves nothing beyond the periodic checkpoints and exits with 143. Under SLURM (srun, not torchrun), SIGUSR1
  (`#SBATCH --signal=SIGUSR1@90`) stops every rank at the same training step after an hpc checkpoint and
  `scontrol requeue` (SlurmRequeue); the requeued job resumes from it by itself. `fit` ends by printing where its
  checkpoints and logs are.
- Checkpoints are read with `weights_only=True` (checkpoints.load_checkpoint, whatever the environment
  says); `--ckpt_path last` resumes model, optimiser, scheduler, loop counters and the data stream of the
  same run. A `--ckpt_path` of another stage than the configured model is an error. Stage weights for
  another stage come in through init arguments (e.g. EndToEnd.heatmap_checkpoint), never through --ckpt_path.
"""

from __future__ import annotations

import csv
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
from lightning.pytorch.callbacks import ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI
from lightning.pytorch.loggers import Logger, TensorBoardLogger
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities import rank_zero_only
from lightning.pytorch.utilities.exceptions import SIGTERMException

from .checkpoints import STAGE_KEY, check_stage, load_checkpoint
from .data.datamodule import EgoPoseDataModule
from .errors import InputError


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

    def on_save_checkpoint(self, trainer: Trainer, pl_module: LightningModule, checkpoint: dict) -> None:
        if self._epoch_end:
            loops = checkpoint["loops"]["fit_loop"]
            for counts in loops["epoch_progress"].values():
                counts["completed"] = counts["processed"]
            batches = loops["epoch_loop.batch_progress"]
            batches["current"] = dict.fromkeys(batches["current"], 0)
            batches["is_last_batch"] = False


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


class RunCSVLogger(Logger):
    """`<root>/metrics.csv`: a row per logged step (its metrics and `step`), appended to across runs in the same
    directory (a resumed or requeued run, a later validate / test; Lightning's CSVLogger deletes the file), the
    header (sorted names) rewritten when new names appear. Rows are written every `flush_every_n_steps` steps and
    at the end. Hyper-parameters are left to the TensorBoardLogger beside it (hparams.yaml in the same folder)."""

    def __init__(self, root: str | Path, flush_every_n_steps: int = 100):
        super().__init__()
        self.root, self.flush_every_n_steps = Path(root), flush_every_n_steps
        self.rows: list[dict] = []

    @property
    def name(self) -> str:
        return ""

    @property
    def version(self) -> str:
        return ""

    @property
    def save_dir(self) -> str:
        return str(self.root)

    @property
    def log_dir(self) -> str:
        return str(self.root)

    @rank_zero_only
    def log_hyperparams(self, params, *args, **kwargs) -> None:
        pass

    @rank_zero_only
    def log_metrics(self, metrics: dict, step: int | None = None) -> None:
        step = len(self.rows) if step is None else step
        self.rows.append({**{k: v.item() if isinstance(v, torch.Tensor) else v for k, v in metrics.items()},
                          "step": step})
        if (step + 1) % self.flush_every_n_steps == 0:
            self.save()

    @rank_zero_only
    def save(self) -> None:
        if not self.rows:
            return
        path = self.root / "metrics.csv"
        old_names: list[str] = []
        if path.is_file():
            with path.open(newline="") as f:
                old_names = list(csv.DictReader(f).fieldnames or [])
        names = sorted(set(old_names).union(*self.rows))
        rewrite, old_rows = not path.is_file() or names != old_names, []
        if rewrite and path.is_file():  # new names: the header grows, the rows so far are written again under it
            with path.open(newline="") as f:
                old_rows = list(csv.DictReader(f))
        self.root.mkdir(parents=True, exist_ok=True)
        with path.open("w" if rewrite else "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=names)
            if rewrite:
                writer.writeheader()
                writer.writerows(old_rows)
            writer.writerows(self.rows)
        self.rows = []

    @rank_zero_only
    def finalize(self, status: str) -> None:
        self.save()


class ShortErrorParser(LightningArgumentParser):
    """A command-line or config error as one line and a hint, without the ~100-line usage jsonargparse prints."""

    def error(self, message: str, ex: Exception | None = None):
        if not self.exit_on_error:  # jsonargparse trying alternatives (Union subtypes): it expects the raise
            return super().error(message, ex)
        prog = (getattr(ex, "subcommand_parser", None) or self).prog.replace(" [options]", "")
        sys.stderr.write(f"{prog}: error: {_one_line(message)}\n{prog} --help lists every option\n")
        self.exit(2)


def _one_line(message: str) -> str:
    """jsonargparse's message on one line: for a class that rejected a value, its path and the reason."""
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    for i, line in enumerate(lines[:-1]):
        if line.startswith("- Problem with given class_path"):
            return f"{lines[0]} {line.removeprefix('- Problem with given ')} {lines[i + 1]}"
    return " ".join(lines[:2])


class WeightsOnlyCheckpointIO(TorchCheckpointIO):
    """The Trainer's checkpoint reads (--ckpt_path FILE, last, hpc) through checkpoints.load_checkpoint."""

    def load_checkpoint(self, path, map_location=None, weights_only=None) -> dict:
        return load_checkpoint(path)


class EgoPoseCLI(LightningCLI):
    def add_arguments_to_parser(self, parser) -> None:
        parser.add_argument("--checkpoint_every_n_steps", type=int, default=500,
                            help="steps between two saves of checkpoints/last.ckpt")
        parser.add_argument("--shards_root", type=str, default="data",
                            help="folder holding one shard folder per source; conf/data/*.yaml use ${shards_root}")
        parser.add_argument("--progress_bar_refresh_rate", type=int | None, default=None,
                            help="steps between progress-bar refreshes; 0: no bar (the default under SLURM), "
                                 "None: 1 elsewhere")

    # A private LightningCLI hook (tests/test_dependency_apis.py checks it): the public instantiate_trainer(**kwargs)
    # replaces the configured callbacks / plugins instead of adding to them, and the stage's monitor is known only here.
    def _instantiate_trainer(self, config: dict, callbacks: list) -> Trainer:
        root = Path(config.get("default_root_dir") or "runs/default")
        config["default_root_dir"] = str(root)
        if config.get("logger") in (None, True):
            # fixed log dir (no version_N): a resumed or requeued run keeps writing into the same place
            config["logger"] = [TensorBoardLogger(root, name="", version=""), RunCSVLogger(root)]
        own = self.config[self.subcommand] if self.subcommand else {}
        monitor, mode = getattr(self.model, "monitor", ("val/loss", "min"))  # the stage's own (instantiated first)
        every = own.get("checkpoint_every_n_steps", 500)
        callbacks = [*callbacks, BestCheckpoint(monitor, mode), PeriodicCheckpoint(every)]
        plugins = config.get("plugins")
        plugins = [*(plugins if isinstance(plugins, list) else [plugins] if plugins else []), WeightsOnlyCheckpointIO()]
        if under_slurm() and not any(isinstance(p, SLURMEnvironment) for p in plugins):
            plugins.append(SLURMEnvironment(auto_requeue=False))  # SlurmRequeue replaces Lightning's handler
            callbacks.append(SlurmRequeue())
        config["plugins"] = plugins
        refresh = own.get("progress_bar_refresh_rate")
        refresh = (0 if under_slurm() else 1) if refresh is None else refresh
        if refresh == 0:
            config["enable_progress_bar"] = False
        elif config.get("enable_progress_bar") is not False:
            callbacks.append(TQDMProgressBar(refresh_rate=refresh))
        return super()._instantiate_trainer(config, callbacks)

    def after_fit(self) -> None:
        """The last lines of `fit` (rank 0): where its checkpoints and logs are."""
        trainer = self.trainer
        if not trainer.is_global_zero:
            return
        saved = []
        for callback in trainer.callbacks:
            if isinstance(callback, BestCheckpoint) and callback.best_model_path:
                score = callback.best_model_score
                saved.append(f"{callback.best_model_path} ({callback.monitor} {float(score):.4g})"
                             if score is not None else callback.best_model_path)
            elif isinstance(callback, PeriodicCheckpoint) and callback.last_model_path:
                saved.append(callback.last_model_path)
        root = trainer.default_root_dir
        print(f"checkpoints: {', '.join(saved) or 'none saved'}")
        print(f"logs: {Path(root) / 'metrics.csv'}, {Path(root) / 'config.yaml'}, tensorboard --logdir {root}")

    def parse_arguments(self, parser: LightningArgumentParser, args) -> None:
        """After parsing, a --ckpt_path file is read weights-only and must hold the configured stage: LightningCLI
        would next switch the run to the checkpoint's class (tests/test_bad_input.py, the wrong-stage case)."""
        super().parse_arguments(parser, args)
        config = self.config.get(self.config.get("subcommand") or "", {})
        path, model = config.get("ckpt_path"), config.get("model")
        if path and Path(path).is_file() and model is not None and model.get("class_path"):
            check_stage(path, load_checkpoint(path).get(STAGE_KEY), [model.class_path.rsplit(".", 1)[-1]])


def run_lightning_cli(argv: list[str]) -> EgoPoseCLI:
    """Run the CLI on `argv` (e.g. ["fit", "--config", "conf/lifting_cpu.yaml"])."""
    from jsonargparse import set_parsing_settings

    set_parsing_settings(omegaconf_absolute_to_relative_paths=True)

    try:
        return _make_cli(argv)
    except Requeued as e:  # every rank, at the same step; SLURM restarts the job, which resumes from it
        print(f"egopose: requeued after saving {e}", file=sys.stderr)
        sys.exit(0)
    except SIGTERMException:  # Lightning stops at the next step and would exit 0: a scheduler must see it stopped
        print("egopose: stopped by SIGTERM (resume with --ckpt_path last)", file=sys.stderr)
        sys.exit(128 + signal.SIGTERM)
    except (FileNotFoundError, InputError) as e:  # a missing file or bad input: one line, no traceback
        print(f"egopose: error: {e}", file=sys.stderr)
        sys.exit(2)
    except ValueError as e:
        cause = _configuration_error(e)
        if cause is None:
            raise
        print(f"egopose: error: {cause}", file=sys.stderr)
        sys.exit(2)


def _frames(error: BaseException) -> list[str]:
    """Files of the frames of `error`'s traceback, outermost first."""
    files, tb = [], error.__traceback__
    while tb is not None:
        files.append(tb.tb_frame.f_code.co_filename)
        tb = tb.tb_next
    return files


def _raised_in(error: BaseException) -> str:
    """File of the frame that raised `error`."""
    return (_frames(error) or [""])[-1]


def _configuration_error(error: ValueError) -> ValueError | None:
    """When jsonargparse failed to build a class because this package's code rejected its arguments (a
    checkpoint of the wrong stage, sizes that do not match, a geometric albumentations transform, ...), that
    ValueError; else None. jsonargparse wraps it in its own ValueError listing every Union subtype it tried, or
    lets it through as it is (a dataclass argument group)."""
    package = str(Path(__file__).parent)
    if _raised_in(error).startswith(package) and any("jsonargparse" in f for f in _frames(error)):
        return error
    if "jsonargparse" not in _raised_in(error):
        return None
    seen, cause = set(), error.__cause__ or error.__context__
    while cause is not None and id(cause) not in seen:
        seen.add(id(cause))
        if isinstance(cause, ValueError) and _raised_in(cause).startswith(package):
            return cause
        cause = cause.__cause__ or cause.__context__
    return None


def _make_cli(argv: list[str]) -> EgoPoseCLI:
    from .callbacks import ResultsReport

    return EgoPoseCLI(
        LightningModule,
        EgoPoseDataModule,
        parser_class=ShortErrorParser,
        subclass_mode_model=True,
        parser_kwargs={"parser_mode": "omegaconf+", "default_env": False, "prog": "egopose"},
        save_config_kwargs={"overwrite": True},
        trainer_defaults={"default_root_dir": "runs/default", "callbacks": [ResultsReport()]},
        args=None if argv == sys.argv[1:] else argv,  # None: LightningCLI reads sys.argv without a warning
        auto_configure_optimizers=False,
    )
