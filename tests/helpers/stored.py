"""The stored stage checkpoints of tests/fixtures/checkpoints (zero weights, saved before the modules moved)."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

STORED = Path(__file__).resolve().parents[1] / "fixtures" / "checkpoints"


def stored_checkpoint(name: str, into: Path) -> Path:
    """The stored `name` checkpoint (heatmap, lifting, end_to_end) unpacked into `into`; its path."""
    path = into / f"{name}.ckpt"
    with gzip.open(STORED / f"{name}.ckpt.gz", "rb") as f, open(path, "wb") as out:
        shutil.copyfileobj(f, out)
    return path
