"""`egopose fit | validate | test | predict`: LightningCLI wired to the stages and the datamodule.

- Configs are YAML files in conf/ parsed in `omegaconf+` mode: `${...}` interpolation sees later config
  files and command-line overrides.
- Every run writes into `trainer.default_root_dir` (default `runs/<job>`): config.yaml (resolved;
  overwritten on a SLURM requeue), TensorBoard events, metrics.csv (appended to by a resumed run or a
  later validate / test in the same directory), checkpoints/{best,last}.ckpt, figures and the test report.
- A missing shard pattern or checkpoint file, a wrong config key or a bad value, or bad input
  (errors.InputError: a bad sample, a source with no samples, an unreadable checkpoint or one of another
  stage) ends the command with one line on stderr (a config error adds a hint) and exit code 2. SIGTERM
  stops a `fit` at the next step, saves checkpoints/last.ckpt there (one process) and exits with 143, SIGINT
  (Ctrl-C) with 130; validate / test / predict end at once with 143 (processes.stop_at_sigterm).
  Under SLURM (srun, not torchrun), SIGUSR1 (`#SBATCH --signal=SIGUSR1@90`) or SIGTERM (preemption)
  stops every rank at the same training step after an hpc checkpoint (and `scontrol requeue` for SIGUSR1;
  SlurmRequeue), and a `fit` with no --ckpt_path resumes from the run directory's newest checkpoint (hpc or
  last), so a requeued job goes on by itself. `fit` ends by printing where its checkpoints and logs are.
- Checkpoints are read with `weights_only=True` (training/checkpoints.py load_checkpoint, whatever the environment
  says); `--ckpt_path last` resumes model, optimiser, scheduler, loop counters and the data stream of the
  same run. A `--ckpt_path` of another stage than the configured model is an error. Stage weights for
  another stage come in through init arguments (e.g. EndToEnd.heatmap_checkpoint), never through --ckpt_path.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

from lightning.fabric.plugins.environments import SLURMEnvironment
from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.callbacks import LearningRateMonitor, TQDMProgressBar
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.utilities.exceptions import SIGTERMException

from ..data.datamodule import EgoPoseDataModule
from ..errors import InputError
from ..training.checkpoints import (
    STAGE_KEY,
    BestCheckpoint,
    PeriodicCheckpoint,
    WeightsOnlyCheckpointIO,
    check_stage,
    load_checkpoint,
    newest_checkpoint,
)
from ..training.csv_logger import RunCSVLogger
from ..training.slurm import Requeued, SlurmRequeue, resume_point, under_slurm

DEFAULT_ROOT = "runs/default"  # trainer.default_root_dir when a config names none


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


class EgoPoseCLI(LightningCLI):
    """LightningCLI plus --checkpoint_every_n_steps, --shards_root, --progress_bar_refresh_rate: a fixed log dir
    (TensorBoard, metrics.csv), best / periodic checkpoints, weights-only checkpoint IO, SLURM requeue."""

    def __init__(self, *args, subcommand: str | None = None, **kwargs):
        self.requested_subcommand = subcommand
        super().__init__(*args, **kwargs)

    def subcommands(self) -> dict[str, set[str]]:
        """LightningCLI's subcommands, or only the one `egopose` was asked for: each builds its own parser of every
        trainer, model and data argument, about a second of every start."""
        every = LightningCLI.subcommands()
        wanted = self.requested_subcommand
        return {wanted: every[wanted]} if wanted in every else every

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_argument("--checkpoint_every_n_steps", type=int, default=500,
                            help="steps between two saves of checkpoints/last.ckpt")
        parser.add_argument("--shards_root", type=str, default="data",
                            help="folder holding one shard folder per source; conf/data/*.yaml use ${shards_root}")
        parser.add_argument("--requeue_check_every_n_steps", type=int, default=10,
                            help="under SLURM: steps between two checks for SIGUSR1 / SIGTERM (one all-reduce each); "
                                 "the signal's lead must cover them and the hpc save")
        parser.add_argument("--progress_bar_refresh_rate", type=int | None, default=None,
                            help="steps between progress-bar refreshes; 0: no bar (the default under SLURM), "
                                 "None: 1 elsewhere")

    # A private LightningCLI hook (tests/unit/test_dependency_apis.py checks it): the public
    # instantiate_trainer(**kwargs) replaces the configured callbacks / plugins instead of adding to them, and the
    # stage's monitor is known only here.
    def _instantiate_trainer(self, config: dict, callbacks: list) -> Trainer:
        root = Path(config.get("default_root_dir") or DEFAULT_ROOT)
        config["default_root_dir"] = str(root)
        if config.get("logger") in (None, True):
            # fixed log dir (no version_N): a resumed or requeued run keeps writing into the same place
            config["logger"] = [TensorBoardLogger(root, name="", version=""), RunCSVLogger(root)]
        own = self.config[self.subcommand] if self.subcommand else {}
        monitor, mode = getattr(self.model, "monitor", ("val/loss", "min"))  # the stage's own (instantiated first)
        every = own.get("checkpoint_every_n_steps", 500)
        callbacks = [*callbacks, BestCheckpoint(monitor, mode), PeriodicCheckpoint(every)]
        configured = [*callbacks, *(config.get("callbacks") or [])]
        if config.get("logger") is not False and not any(isinstance(c, LearningRateMonitor) for c in configured):
            callbacks.append(LearningRateMonitor(logging_interval="step"))  # the effective lr (warm-up, schedule)
        plugins = config.get("plugins")
        plugins = [*(plugins if isinstance(plugins, list) else [plugins] if plugins else []), WeightsOnlyCheckpointIO()]
        if under_slurm() and not any(isinstance(p, SLURMEnvironment) for p in plugins):
            plugins.append(SLURMEnvironment(auto_requeue=False))  # SlurmRequeue replaces Lightning's handler
            callbacks.append(SlurmRequeue(own.get("requeue_check_every_n_steps", 10)))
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

    # A private LightningCLI hook (tests/unit/test_dependency_apis.py checks it): Lightning's own reads the whole
    # --ckpt_path file on every rank (torch.load, no mmap) to take its hyper-parameters, before any check; no public
    # hook runs between parsing and that read.
    def _parse_ckpt_path(self) -> None:
        """The checkpoint to start from: on a `fit` under SLURM with no --ckpt_path, the run directory's newest
        (training/slurm.py resume_point); its metadata read memory-mapped; its stage checked against the
        configured model (LightningCLI would next switch the run to the checkpoint's class); its init arguments
        merged into the model's config, as LightningCLI does."""
        subcommand = self.config.get("subcommand")
        if not subcommand:
            return
        config = self.config[subcommand]
        root = config.get("trainer", {}).get("default_root_dir") or DEFAULT_ROOT
        if subcommand == "fit" and config.get("ckpt_path") is None:
            if under_slurm():
                config["ckpt_path"] = resume_point(root)
            else:
                warn_if_overwriting(root)
        path, model = config.get("ckpt_path"), config.get("model")
        if not (path and Path(path).is_file()):
            return
        ckpt = load_checkpoint(path, metadata_only=True)
        if model is not None and model.get("class_path"):
            check_stage(path, ckpt.get(STAGE_KEY), [model.class_path.rsplit(".", 1)[-1]])
        hparams = {k: v for k, v in ckpt.get("hyper_parameters", {}).items() if k != "_instantiator"}
        if "_class_path" in hparams:
            hparams = {"class_path": hparams.pop("_class_path"), "dict_kwargs": hparams}
        if hparams:
            self.config = self.parser.parse_object({subcommand: {"model": hparams}}, self.config)


def warn_if_overwriting(root: str | Path) -> None:
    """A `fit` without --ckpt_path outside SLURM starts from the beginning: say so when `root` already holds a
    checkpoint it will overwrite."""
    found = newest_checkpoint(root)
    if found is not None and os.environ.get("LOCAL_RANK", "0") == "0" and os.environ.get("RANK", "0") == "0":
        print(f"egopose: {root} holds {found[0]} (step {found[1]}): this fit starts from the beginning and "
              "overwrites it; --ckpt_path last resumes instead", file=sys.stderr)


def run_lightning_cli(argv: list[str]) -> EgoPoseCLI:
    """Run the CLI on `argv` (e.g. ["fit", "--config", "conf/lifting_cpu.yaml"])."""
    from jsonargparse import set_parsing_settings

    set_parsing_settings(omegaconf_absolute_to_relative_paths=True)

    try:
        return _make_cli(argv)
    except Requeued as e:  # every rank, at the same step; SLURM restarts the job, which resumes from it
        print(f"egopose: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    except SIGTERMException:  # Lightning stops at the next step and would exit 0: a scheduler must see it stopped
        print("egopose: stopped by SIGTERM (resume with --ckpt_path last)", file=sys.stderr)
        sys.exit(128 + signal.SIGTERM)
    except SystemExit as e:  # Lightning ends a run stopped by Ctrl-C / SIGINT with exit(1): say so, exit 130
        if e.code == 1 and isinstance(e.__context__, KeyboardInterrupt):
            print("egopose: stopped by SIGINT (resume with --ckpt_path last)", file=sys.stderr)
            sys.exit(128 + signal.SIGINT)
        raise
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


def _configuration_error(error: ValueError) -> Exception | None:
    """When jsonargparse failed to build a class because this package's code rejected its arguments (a
    checkpoint of the wrong stage or a missing one, sizes that do not match, a geometric albumentations
    transform, ...), that ValueError or FileNotFoundError; else None. jsonargparse wraps it in its own ValueError
    listing every Union subtype it tried, or lets it through as it is (a dataclass argument group)."""
    package = str(Path(__file__).parents[1])  # egopose_pl/
    if _raised_in(error).startswith(package) and any("jsonargparse" in f for f in _frames(error)):
        return error
    if "jsonargparse" not in _raised_in(error):
        return None
    seen, cause = set(), error.__cause__ or error.__context__
    while cause is not None and id(cause) not in seen:
        seen.add(id(cause))
        if isinstance(cause, (ValueError, FileNotFoundError)) and _raised_in(cause).startswith(package):
            return cause
        cause = cause.__cause__ or cause.__context__
    return None


def _make_cli(argv: list[str]) -> EgoPoseCLI:
    from ..evaluation.callbacks import ResultsReport

    return EgoPoseCLI(
        LightningModule,
        EgoPoseDataModule,
        parser_class=ShortErrorParser,
        subclass_mode_model=True,
        parser_kwargs={"parser_mode": "omegaconf+", "default_env": False, "prog": "egopose"},
        save_config_kwargs={"overwrite": True},
        trainer_defaults={"default_root_dir": DEFAULT_ROOT, "callbacks": [ResultsReport()]},
        args=None if argv == sys.argv[1:] else argv,  # None: LightningCLI reads sys.argv without a warning
        auto_configure_optimizers=False,
        subcommand=argv[0] if argv else None,
    )
