"""`egopose` command line.

Tool commands (argparse): `data check`, `evaluate`, `export`, `infer`, `heatmaps`, `demo`, `experiment`. Everything else
(`fit`, `validate`, `test`, `predict`) goes to LightningCLI.
"""

from __future__ import annotations

import argparse
import json
import sys


def data_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="egopose data", description="Inspect shard sets.")
    sub = parser.add_subparsers(dest="command", required=True)
    check = sub.add_parser("check", help="validate every sample; exit 1 when any is bad or none is found")
    check.add_argument("paths", nargs="+", help="shard files, directories or brace patterns")
    check.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args(argv)

    from .data.shards import check_shards

    try:
        report = check_shards(args.paths, progress=not args.json)
    except FileNotFoundError as e:
        parser.exit(2, f"egopose data check: {e}\n")
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(f"{report.samples} good samples, {len(report.errors)} bad")
        for title, counts in (("source", report.by_source), ("split", report.by_split),
                              ("action category", report.by_category)):
            print(f"by {title}:")
            for name, n in sorted(counts.items()):
                print(f"  {name:>20}: {n}")
        for err in report.errors:
            print(f"BAD {err['shard']} {err['key']}: {err['reason']}")
    if not report.samples:
        print(f"egopose data check: no samples in {' '.join(args.paths)}", file=sys.stderr)
    return 1 if report.errors or not report.samples else 0


def _lazy(target: str):
    """A tool command `module:function` imported only when called (keeps `egopose --help` fast)."""

    def run(argv: list[str]) -> int:
        import importlib

        module, func = target.split(":")
        return getattr(importlib.import_module(module), func)(argv) or 0

    return run


TOOL_COMMANDS = {
    "data": data_main,
    "export": _lazy("egopose_pl.export:main"),
    "evaluate": _lazy("egopose_pl.evaluate:main"),
    "infer": _lazy("egopose_pl.infer:main"),
    "heatmaps": _lazy("egopose_pl.stage1_heatmaps:main"),
    "demo": _lazy("egopose_pl.experiments:demo_main"),
    "experiment": _lazy("egopose_pl.experiments:experiment_main"),
}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in TOOL_COMMANDS:
        sys.exit(TOOL_COMMANDS[argv[0]](argv[1:]))
    from .lightning_cli import run_lightning_cli

    run_lightning_cli(argv)
