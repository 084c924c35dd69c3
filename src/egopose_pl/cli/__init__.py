"""`egopose` command line.

Tool commands (argparse): `data check`, `evaluate`, `export`, `infer`, `heatmaps`, `demo`, `experiment`. Everything else
(`fit`, `validate`, `test`, `predict`) goes to LightningCLI.
"""

from __future__ import annotations

import sys

from ..configs import expand_config_names
from ..errors import InputError
from ..processes import stop_at_sigterm


def _lazy(target: str):
    """A tool command `module:function` imported only when called (keeps `egopose --help` fast)."""

    def run(argv: list[str]) -> int:
        import importlib

        module, func = target.split(":")
        return getattr(importlib.import_module(module), func)(argv) or 0

    return run


# LightningCLI subcommands (YAML configs, conf/), then the tool commands (argparse), each with its one-line help.
LIGHTNING_COMMANDS = {
    "fit": "train a stage (conf/*.yaml + conf/data/*.yaml); run directory runs/<job>: checkpoints, metrics.csv",
    "validate": "a checkpoint (--ckpt_path) on the data config's val sources",
    "test": "a checkpoint on the test sources; results.json / .md / .csv in the run directory",
    "predict": "a checkpoint over the test sources; PosePredictionWriter writes predictions.npz",
}
TOOL_COMMANDS = {
    "data": (_lazy("egopose_pl.cli.data:data_main"),
             "data check PATH...: validate every sample of shard sets, counts per source / split"),
    "evaluate": (_lazy("egopose_pl.evaluation.evaluate:main"),
                 "any stage checkpoint on any shard set, no YAML: results.*"),
    "infer": (_lazy("egopose_pl.inference.infer:main"),
              "images, folders or videos -> 3D poses (poses.json, poses.npz)"),
    "export": (_lazy("egopose_pl.inference.export:main"), "the inference model (image -> 3D pose) as ONNX or .pt2"),
    "heatmaps": (_lazy("egopose_pl.inference.stored_heatmaps:main"),
                 "a heatmap network's maps stored into image shards"),
    "demo": (_lazy("egopose_pl.experiments:demo_main"), "the whole method on generated synthetic data (make demo)"),
    "experiment": (_lazy("egopose_pl.experiments:experiment_main"),
                   "table2 | mixing | motion | stereo: the experiments on synthetic (and mocap) data"),
}


def usage() -> str:
    """`egopose --help`: every command with its one-line description."""
    rows = [*LIGHTNING_COMMANDS.items(), *((name, text) for name, (_, text) in TOOL_COMMANDS.items())]
    lines = ["usage: egopose COMMAND [options]    (egopose COMMAND --help: the options of COMMAND)", "",
             "training and evaluation from YAML configs (LightningCLI):"]
    for i, (name, text) in enumerate(rows):
        if i == len(LIGHTNING_COMMANDS):
            lines += ["", "tools:"]
        lines.append(f"  {name:<11} {text}")
    return "\n".join(lines)


def quiet_known_noise() -> None:
    """Silence the library messages that are wrong or useless for this project, each for the reason beside it."""
    import logging
    import warnings

    # The stages log val/ and test/ epoch metrics already reduced over ranks from sum/count states
    # (stages/base.py _epoch_metrics): every rank logs the same exact value, sync_dist=True would only average it again.
    warnings.filterwarnings("ignore", message=r"It is recommended to use `self\.log\('(val|test)/")
    # The training streams split shards over (rank, worker) themselves and __len__ is the fixed batches_per_epoch,
    # exact for any num_workers (data/streams.py): the duplicate data this warns of cannot happen.
    warnings.filterwarnings("ignore", message=r"Your `IterableDataset` has `__len__` defined")
    # The stages normalise images on the device in on_after_batch_transfer and the datamodule defines no such hook:
    # the stage's hook is the one meant to run.
    warnings.filterwarnings("ignore", message=r"You have overridden `on_after_batch_transfer` in `LightningModule`")
    # Raised by torch >= 2.14 inside Lightning's own utilities/_pytree.py, not by this package.
    warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated")
    # PosePredictionWriter keys each prediction by its sample key and never reads the batch indices this is about.
    warnings.filterwarnings("ignore", message=r"Couldn't infer the batch indices fetched from your dataloader")
    # The experiments run each fit in their own process with its own arguments (cli/lightning.py _make_cli passes them
    # when they are not the command line's): the mix-up of the two this warns of is the intent.
    warnings.filterwarnings("ignore", message=r"LightningCLI's args parameter is intended to run from within Python")
    # An advertisement for a cloud logger on every run.
    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(lambda r: "litlogger" not in r.getMessage())


# Commands that train keep SIGTERM for a clean stop at a step boundary (Lightning's handler, the experiments' own);
# every other command holds nothing worth a wait and ends at once (processes.stop_at_sigterm).
STOP_AT_STEP = ("fit", "demo", "experiment")


def main(argv: list[str] | None = None) -> None:
    """egopose ARGV (default sys.argv[1:]): a tool command runs and exits with its status, any other command goes to
    LightningCLI; no command: the usage on stderr, exit status 2; -h / --help: the usage on stdout, 0."""
    argv = sys.argv[1:] if argv is None else argv
    quiet_known_noise()
    if not argv or argv[0] in ("-h", "--help"):
        print(usage(), file=sys.stdout if argv else sys.stderr)
        sys.exit(0 if argv else 2)
    if argv[0] not in STOP_AT_STEP:
        stop_at_sigterm()
    if argv[0] in TOOL_COMMANDS:
        sys.exit(TOOL_COMMANDS[argv[0]][0](argv[1:]))
    from .lightning import run_lightning_cli

    try:
        argv = expand_config_names(argv)
    except InputError as e:
        print(f"egopose: error: {e}", file=sys.stderr)
        sys.exit(2)
    run_lightning_cli(argv)
