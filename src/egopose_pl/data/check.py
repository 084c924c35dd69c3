"""Checking shard sets: every sample decoded and validated, counts per split and action, index agreement
(`egopose data check`). See docs/data-format.md.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Sequence

from tqdm import tqdm

from ..actions import category_name
from .sample import SampleError, decode
from .shards import expand_paths, index_location, iter_raw_samples, read_index, shard_name


@dataclass
class CheckReport:
    """check_shards' result: good samples, in all and per source / split / action category, and the bad ones
    ({"shard", "key", "reason"})."""

    samples: int = 0
    by_source: Counter = field(default_factory=Counter)
    by_split: Counter = field(default_factory=Counter)
    by_category: Counter = field(default_factory=Counter)
    errors: list = field(default_factory=list)  # {"shard", "key", "reason"}

    def to_dict(self) -> dict[str, Any]:
        return {"samples": self.samples, "by_source": dict(self.by_source), "by_split": dict(self.by_split),
                "by_category": dict(self.by_category), "errors": self.errors}


def check_shards(paths: Sequence[str], progress: bool = True) -> CheckReport:
    """Decode and validate every sample; count good samples per source / split / action category,
    and list bad ones. Also flags shards whose sample count disagrees with their index.json, and malformed
    index.json files. FileNotFoundError when the paths hold no shard."""
    report = CheckReport()
    shards = expand_paths(paths)
    if not shards:
        raise FileNotFoundError(f"no shards in {' '.join(map(str, paths))}")
    indexes: dict[str | None, dict[str, int]] = {None: {}}
    for location in dict.fromkeys(index_location(s) for s in shards):
        index = {} if location is None else read_index(location)
        if isinstance(index, str):
            report.errors.append({"shard": location, "key": "<index>", "reason": index})
        indexes[location] = {} if isinstance(index, str) else index
    for shard in tqdm(shards, desc="check", unit="shard", disable=not progress):
        seen = 0
        try:
            for raw in iter_raw_samples(shard):
                seen += 1
                try:
                    sample = decode(raw, shard)
                except SampleError as e:
                    report.errors.append({"shard": e.shard, "key": e.key, "reason": e.reason})
                    continue
                report.samples += 1
                report.by_source[sample.meta["source"]] += 1
                report.by_split[sample.meta["split"]] += 1
                report.by_category[category_name(sample.meta.get("action_category")) or "none"] += 1
        except SampleError as e:
            report.errors.append({"shard": e.shard, "key": e.key, "reason": e.reason})
        expected = indexes[index_location(shard)].get(shard_name(shard))
        if expected is not None and expected != seen:
            report.errors.append({"shard": shard, "key": "<index>",
                                  "reason": f"index.json says {expected} samples, found {seen}"})
    return report
