"""Processes that still run, read from /proc (Linux): for the tests that no child outlives its parent."""

from __future__ import annotations

from pathlib import Path


def live_members(group: int | None = None, session: int | None = None) -> list[int]:
    """Pids of the live (not zombie) processes of process group `group` or of session `sid`."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            state, _, pgrp, sid = stat.read_text().rsplit(")", 1)[1].split()[:4]
        except OSError:
            continue  # ended while listed
        if state != "Z" and (int(pgrp) == group or int(sid) == session):
            alive.append(int(stat.parent.name))
    return alive
