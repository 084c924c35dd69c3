"""Motion libraries: `--motion` files, directories (searched recursively for .bvh / .npz) and globs, loaded
once, checked, and assigned to train / val / test by clip group, so no clip (and no CMU subject) is in two
splits.

A clip's group is bvh_clip_info's (a CMU subject's trials form one group; a Bandai-Namco clip is its own)
or, for NPZ, the file's stem. Groups are ordered by a hash of their name (independent of the run's seed and
of the order the files are given in) and split like subjects (~70 / 15 / 15, split_subjects). With fewer
than 3 groups every split draws from every clip (a warning says so). A file named directly that cannot be used raises
MotionError; a file found in a directory or by a glob is skipped and counted, naming the file and reason.
"""

from __future__ import annotations

import functools
import glob
import hashlib
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from .body import Motion
from .motion_io import MotionError, bvh_clip_info, load_motion

MOTION_SUFFIXES = (".bvh", ".npz")
SPLITS = ("train", "val", "test")


def split_subjects(n: int) -> list[str]:
    """Split of each of n subjects (or clip groups): ~70 / 15 / 15 train / val / test, >= 1 each when n >= 3."""
    if n < 3:
        return ["train", "val"][:n] if n == 2 else ["train"] * n
    n_test = max(1, round(0.15 * n))
    n_val = max(1, round(0.15 * n))
    return ["train"] * (n - n_val - n_test) + ["val"] * n_val + ["test"] * n_test


@functools.lru_cache(maxsize=512)
def load_clip(path: str, units: str | None = None, joint_map: str | None = None) -> Motion:
    """load_motion, cached per process (a library is loaded once before the workers fork)."""
    return load_motion(path, units, joint_map)


def expand_motion(specs: Sequence[str]) -> list[tuple[str, bool]]:
    """--motion arguments -> [(resolved file, named directly)], sorted within each argument, no repeats.
    A directory or glob that finds no .bvh / .npz file is an error naming it."""
    out: dict[str, bool] = {}
    for spec in specs:
        path = Path(spec)
        if path.is_dir():
            found = sorted(p for p in path.rglob("*") if p.suffix.lower() in MOTION_SUFFIXES and p.is_file())
        elif glob.has_magic(spec):
            found = sorted(Path(p) for p in glob.glob(spec, recursive=True)
                           if Path(p).suffix.lower() in MOTION_SUFFIXES and Path(p).is_file())
        else:
            out.setdefault(str(path.resolve()), True)
            continue
        if not found:
            raise MotionError(spec, "no .bvh / .npz motion files found")
        for p in found:
            out.setdefault(str(p.resolve()), False)
    return list(out.items())


def clip_group(path: str, motion: Motion) -> str:
    """The group a clip is split by: bvh_clip_info's for BVH, the file's stem for NPZ."""
    return bvh_clip_info(path)[1] if path.lower().endswith(".bvh") else motion.name


@dataclass
class MotionLibrary:
    """clips: {split: [file, ...]}; skipped: {file: reason}; shared: every split draws from every clip."""

    clips: dict[str, list[str]] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    shared: bool = False

    def summary(self) -> dict:
        """For summary.json: clip names per split, the skipped files with their reasons."""
        return {"clips": {s: [Path(p).stem for p in self.clips.get(s, [])] for s in SPLITS},
                "shared_across_splits": self.shared, "skipped": dict(self.skipped)}


def motion_library(specs: Sequence[str], units: str | None = None, joint_map: str | None = None) -> MotionLibrary:
    """Expand, load (load_clip: parse + check_motion) and split the clips of `specs` (see the module doc)."""
    library = MotionLibrary()
    groups: dict[str, list[str]] = {}
    for path, direct in expand_motion(specs):
        try:
            motion = load_clip(path, units, joint_map)
        except MotionError as e:
            if direct:
                raise
            library.skipped[path] = str(e)
            continue
        groups.setdefault(clip_group(path, motion), []).append(path)
    if not groups:
        raise MotionError(", ".join(specs), f"no usable motion clip ({len(library.skipped)} skipped)")
    order = sorted(groups, key=lambda g: hashlib.sha1(g.encode()).hexdigest())
    if len(order) < len(SPLITS):
        library.shared = True
        print(f"warning: --motion has {len(order)} clip group(s) ({', '.join(order)}), fewer than the 3 splits: "
              "every split draws from every clip", file=sys.stderr)
        everything = sorted(p for g in order for p in groups[g])
        library.clips = {s: everything for s in SPLITS}
    else:
        for group, split in zip(order, split_subjects(len(order))):
            library.clips.setdefault(split, []).extend(groups[group])
        library.clips = {s: sorted(library.clips[s]) for s in SPLITS}
    return library
