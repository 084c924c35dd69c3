"""`egopose data check PATH...`: validate every sample of shard sets (data/check.py), counts per source / split."""

from __future__ import annotations

import argparse
import json
import sys


def data_main(argv: list[str]) -> int:
    """egopose data check PATH...: validate every sample, print the counts and the bad ones (--json: one object); exit
    status 0, 1 when a sample is bad or none is found, 2 when the paths hold no shard."""
    parser = argparse.ArgumentParser(prog="egopose data", description="Inspect shard sets.")
    sub = parser.add_subparsers(dest="command", required=True)
    check = sub.add_parser("check", help="validate every sample; exit 1 when any is bad or none is found")
    check.add_argument("paths", nargs="+", help="shard files, directories, brace patterns or globs, or webdataset "
                                                "URLs (pipe:CMD, http(s)://...; brace patterns only)")
    check.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args(argv)

    from ..data.check import check_shards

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
