"""Plain tar files of raw sample members, for damaged-shard tests."""

from __future__ import annotations

import io
import tarfile
from pathlib import Path


def write_tar(path: Path, samples: list[dict]) -> Path:
    """Members {ext: bytes} of each sample ("__key__" its key) as a plain tar."""
    with tarfile.open(path, "w") as tar:
        for raw in samples:
            for ext, data in raw.items():
                if ext != "__key__":
                    info = tarfile.TarInfo(f"{raw['__key__']}.{ext}")
                    info.size = len(data)
                    tar.addfile(info, io.BytesIO(data))
    return path

