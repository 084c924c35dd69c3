"""The main jobs, each a sequence of real `egopose` CLI runs on generated synthetic (and mocap) data.

- `egopose demo --out runs/demo` (demo.py): the paper's chain.
- `egopose experiment NAME` for each EXPERIMENTS entry: table2, mixing, motion, stereo (one module each).

An experiment module defines `run(out, seeds, ..., extra, command, part) -> report path` (its sizes are its keyword
defaults; `part`, runner.Part: all of it, or the prepare / one seed's job of a job array, which return None), HELP
(one line), OPTIONS ({option: (type, help)}, the sizes a user may set), QUICK (the sizes of `--quick`) and
QUICK_ARGS (whether `--quick` also appends runner.QUICK_EXTRA to every run). Adding one is its module, one
EXPERIMENTS line and a test (docs/extending.md). Results: results/index.md.
"""

from __future__ import annotations

import argparse
import inspect
import signal
import sys
from pathlib import Path

from ..errors import InputError
from . import mixing, motion, stereo, table2
from .demo import demo, demo_main, demo_parser
from .runner import QUICK_EXTRA, Part, job_lines

EXPERIMENTS = {"table2": table2, "mixing": mixing, "motion": motion, "stereo": stereo}


def defaults(module) -> dict:
    """An experiment's default sizes: its run()'s keyword defaults."""
    return {name: p.default for name, p in inspect.signature(module.run).parameters.items()
            if p.default is not inspect.Parameter.empty}


def experiment_parser() -> argparse.ArgumentParser:
    """`egopose experiment NAME [options] [-- fit/test arguments]`: one subcommand per EXPERIMENTS entry, each with
    its own options (`egopose experiment NAME --help`)."""
    parser = argparse.ArgumentParser(prog="egopose experiment", description="the paper's experiments on synthetic data",
                                     epilog="arguments after -- go to every egopose fit / test an experiment runs")
    commands = parser.add_subparsers(dest="name", required=True, metavar="NAME")
    for name, module in EXPERIMENTS.items():
        sizes = defaults(module)
        sub = commands.add_parser(name, help=module.HELP, description=module.HELP)
        sub.add_argument("--out", default=None, help=f"output folder (default: runs/{name})")
        sub.add_argument("--seeds", type=int, default=None, help=f"seeds per arm (default: {sizes['seeds']})")
        sub.add_argument("--quick", action="store_true",
                         help="a tiny size for tests (64 px, a few steps); options given explicitly win")
        parts = sub.add_mutually_exclusive_group()
        parts.add_argument("--jobs", action="store_true",
                           help="print the experiment as job-array lines instead of running it: the --prepare job, "
                                "one --seed job per seed (side by side), then the report job")
        parts.add_argument("--prepare", action="store_true",
                           help="only what the seeds share: the data (and any run common to every seed)")
        parts.add_argument("--seed", type=int, default=None,
                           help="only this seed's runs (after --prepare; beside other seeds' jobs); no report")
        for option, (kind, text) in module.OPTIONS.items():
            sub.add_argument(f"--{option.replace('_', '-')}", type=kind, default=None,
                             help=f"{text} (default: {sizes[option]})")
    return parser


def experiment_main(argv: list[str]) -> int:
    """`egopose experiment NAME [options] [-- FIT/TEST ARGS]`: run NAME at its sizes (--quick: a test's) and print
    its report; exit 0, or 2 with one line on stderr."""
    cut = argv.index("--") if "--" in argv else len(argv)
    a, extra = experiment_parser().parse_args(argv[:cut]), argv[cut + 1:]
    module = EXPERIMENTS[a.name]
    given = {k: getattr(a, k) for k in ("seeds", *module.OPTIONS) if getattr(a, k) is not None}
    sizes = {**(module.QUICK if a.quick else {}), **given}
    if a.quick and module.QUICK_ARGS:
        extra = [*QUICK_EXTRA, *extra]
    out = Path(a.out or f"runs/{a.name}")
    if a.jobs:
        print("\n".join(job_lines(argv, sizes.get("seeds", defaults(module)["seeds"]))))
        return 0
    part = Part(prepare=a.prepare, seed=a.seed)
    try:
        report = module.run(out, **sizes, extra=extra, command=" ".join(["egopose", "experiment", *argv]), part=part)
    except InputError as e:  # another size in `out`, a missing corpus or a bad motion file, named
        print(f"egopose experiment {a.name}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C between two runs (inside one, the run's own handler ends it)
        print(f"egopose experiment {a.name}: interrupted: rerun the same command to resume", file=sys.stderr)
        return 128 + signal.SIGINT
    if report is None:
        print(f"[experiment] {'prepared' if part.prepare else f'seed {part.seed} done'}: the report job (the same "
              "command without --prepare / --seed) writes the report once every part has run")
        return 0
    print(report.read_text())
    print(f"[experiment] report: {report}")
    return 0


__all__ = ["EXPERIMENTS", "demo", "demo_main", "demo_parser", "experiment_main", "experiment_parser"]
