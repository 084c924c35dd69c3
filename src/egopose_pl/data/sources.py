"""A data source (SourceConfig: shards, weight, augmentation profile, use_3d), its shard URLs (an error when
none holds a sample) and the views its samples carry (all mono or all the same multi-view set).
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass
from typing import Literal

from ..errors import InputError
from .augment import PROFILES, ProfileName
from .sample import SampleError
from .shards import expand_paths, first_raw_sample


@dataclass
class SourceConfig:
    """One shard set. `shards`: files, directories, brace patterns or globs, or webdataset URLs (`pipe:CMD`,
    http(s)://, ...: brace patterns only) (shards.expand_paths);
    `weight`: its share of the training mix; `augmentation`: its training profile (augment.PROFILES);
    `use_3d`: whether its 3D labels are used; `lifter_input` (pose-only mode): "rendered" (detector-like
    maps from the 2D labels, corruption.py) or "stored" (the samples' heatmaps.npy, e.g. from
    `egopose heatmaps`, moved with the labels by the augmentation); `view`: read that one view of multi-view
    samples as mono samples (Sample.one_view: the 3D in that camera's frame), None: the samples as stored."""

    name: str
    shards: list[str]
    weight: float = 1.0
    augmentation: ProfileName = "fisheye"
    use_3d: bool = True
    lifter_input: Literal["rendered", "stored"] = "rendered"
    view: str | None = None

    def __post_init__(self):
        if not (isinstance(self.weight, (int, float)) and math.isfinite(self.weight) and self.weight >= 0):
            raise ValueError(f"source {self.name!r}: weight must be a finite number >= 0, got {self.weight!r}")
        if self.augmentation not in PROFILES:
            raise ValueError(f"source {self.name!r}: augmentation {self.augmentation!r} is none of {list(PROFILES)}")
        if self.lifter_input not in ("rendered", "stored"):
            raise ValueError(f"source {self.name!r}: lifter_input {self.lifter_input!r} is neither 'rendered' "
                             "nor 'stored'")


def source_urls(cfg: SourceConfig) -> list[str]:
    """The shard files of a source; FileNotFoundError naming the source and the pattern that matched nothing,
    InputError naming the source when its shards hold no sample."""
    try:
        urls = expand_paths(cfg.shards)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"source {cfg.name!r}: {e}") from None
    if not urls:
        raise FileNotFoundError(f"source {cfg.name!r}: no shards in {cfg.shards}")
    twice = sorted(u for u, n in Counter(urls).items() if n > 1)
    if twice:  # read twice, its samples would be scored (or drawn) twice
        raise InputError(f"source {cfg.name!r}: shard(s) listed more than once by {cfg.shards}: {', '.join(twice[:3])}"
                         f"{', ...' if len(twice) > 3 else ''}")
    try:
        first = first_raw_sample(urls)
    except SampleError as e:  # every shard damaged or empty: the damage is the news, not "no samples"
        raise InputError(f"source {cfg.name!r}: no sample could be read from its {len(urls)} shard(s): {e}") from None
    if first is None:
        raise InputError(f"source {cfg.name!r}: no samples in its {len(urls)} shard(s) ({', '.join(urls[:3])}"
                         f"{', ...' if len(urls) > 3 else ''})")
    return urls


def run_views(sources: list[tuple[SourceConfig, list[str]]]) -> tuple[str, ...]:
    """The kind of a run of (config, shard urls) sources, as each source's first sample shows (a source with a
    `view` is mono): () when all are mono, else the view names all of them hold (multi-view / stereo samples,
    `<view>.kp2d.npy`), in their json `views` order (the order of the batches' view axis). InputError naming the
    sources when mono and multi-view sources are mixed (one run reads one kind) or multi-view sources hold
    different views."""
    views = {cfg.name: () if cfg.view is not None else _first_views(urls) for cfg, urls in sources}
    stereo = [f"{name!r} (views {', '.join(v)})" for name, v in views.items() if v]
    if not stereo:
        return ()
    mono = [repr(name) for name, v in views.items() if not v]
    if mono:
        raise InputError(f"sources {', '.join(stereo)} hold multi-view (stereo) samples and sources {', '.join(mono)} "
                         "mono ones: one run reads one kind (its batches hold one image per sample, or one per view); "
                         "train them apart")
    kinds = set(views.values())
    if len(kinds) > 1:
        raise InputError(f"sources {', '.join(stereo)} hold different views: a multi-view run's batches hold the same "
                         "views in the same order")
    return kinds.pop()


def _first_views(urls: list[str]) -> tuple[str, ...]:
    """The view names of the first sample of `urls` (() for a mono one): from its view members, in its json's
    `views` order when that lists the same names (sorted otherwise, e.g. a json that does not parse)."""
    raw = first_raw_sample(urls) or {}
    names = sorted(m.partition(".")[0] for m in raw if m.endswith(".kp2d.npy") and m != "kp2d.npy")
    if not names:
        return ()
    try:
        listed = list(json.loads(raw["json"])["views"])
        ordered = sorted(listed) == names
    except (KeyError, TypeError, ValueError):  # no json, not an object, does not parse
        ordered = False
    return tuple(listed if ordered else names)
