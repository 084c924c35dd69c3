"""The tar format of shards: a writer of plain ustar members, and a reader that checks every header, pax record
and the bytes after the end-of-archive (damage is tarfile.ReadError, never a silent loss or a hang).
"""

from __future__ import annotations

import io
import os
import tarfile
from pathlib import Path
from typing import Iterator, Mapping

STREAM_PIECE = 1 << 24  # bytes read at a time from a stream of unknown length


class TarWriter:
    """One tar written as `<path>.tmp` and renamed to `path` by `close` (`abort` deletes it), so a file under
    its final name is complete. Members get mode 0o644 and mtime 0: the same samples give the same bytes."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self._tar = tarfile.open(self.tmp, "w")

    def add(self, key: str, members: Mapping[str, bytes]) -> int:
        """Write `<key>.<ext>` for each ext -> bytes (keys starting with '__' skipped); returns the bytes added."""
        nbytes = 0
        for ext, data in members.items():
            if ext.startswith("__"):
                continue
            info = tarfile.TarInfo(f"{key}.{ext}")
            info.size, info.mode, info.mtime = len(data), 0o644, 0
            self._tar.addfile(info, io.BytesIO(data))
            nbytes += len(data)
        return nbytes

    def close(self) -> None:
        self._tar.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        self._tar.close()
        self.tmp.unlink(missing_ok=True)


_ZERO_BLOCK = bytes(512)


_REGULAR_TYPES = (b"0", b"\0", b"7")


def _tar_number(field: bytes) -> int:
    """A tar header number: octal text, or GNU base-256 (first byte 0x80 / 0xff)."""
    if field[0] in (0o200, 0o377):
        value = int.from_bytes(field[1:], "big")
        return value - (1 << (8 * len(field) - 8)) if field[0] == 0o377 else value
    text = field.split(b"\0", 1)[0].strip()
    try:
        return int(text or b"0", 8)
    except ValueError:
        raise tarfile.ReadError(f"invalid header number {field!r}") from None


def _pax_records(data: bytes) -> dict[str, str]:
    """pax extended header records ("<len> <key>=<value>\n", len counting the whole record) -> {key: value};
    tarfile.ReadError for a record whose length does not frame it (zero, past the header's data, not ending in a
    newline: a loop or a misread otherwise) or a non-numeric size."""
    out, pos = {}, 0
    while pos < len(data) and data[pos:pos + 1] != b"\0":
        space = data.find(b" ", pos, pos + 21)
        digits = data[pos:space] if space > pos else b""
        length = int(digits) if digits.isdigit() else 0
        end = pos + length
        if length <= len(digits) + 1 or end > len(data) or data[end - 1:end] != b"\n":
            raise tarfile.ReadError(f"bad pax header record at byte {pos} of {len(data)}")
        key, _, value = data[space + 1:end - 1].partition(b"=")
        out[key.decode("utf-8", "surrogateescape")] = value.decode("utf-8", "surrogateescape")
        pos = end
    if "size" in out and not out["size"].isdigit():
        raise tarfile.ReadError(f"bad pax size {out['size']!r}")
    return out


_TAIL_LIMIT = 1 << 20  # bytes after the end-of-archive block read to check them (records pad to 10240)


def check_tail(f) -> None:
    """After the end-of-archive block only zero padding may follow: tarfile.ReadError naming what does (a second
    archive concatenated into one stream, a writer that keeps writing), read at most _TAIL_LIMIT bytes."""
    tail = f.read(_TAIL_LIMIT + 1)
    if len(tail) > _TAIL_LIMIT:
        raise tarfile.ReadError(f"data after end of archive: more than {_TAIL_LIMIT} bytes follow it")
    if tail.strip(b"\0"):
        raise tarfile.ReadError(f"data after end of archive: {len(tail)} bytes, not zero padding (concatenated "
                                "archives are read as one shard each, not one stream)")


def tar_files(f, file_size: int | None = None) -> Iterator[tuple[str, bytes]]:
    """(name, bytes) of each regular file of an uncompressed tar stream, in order, with far fewer calls
    than tarfile: ustar / GNU / pax headers (long names from GNU 'L' or pax 'path', pax 'size'), header
    checksums checked, other member types skipped. A short read, a bad checksum or a missing
    end-of-archive block raises tarfile.ReadError (tarfile's stream mode stops silently on some).
    `file_size`: the bytes of a regular file (a member declaring more than follow is refused before any
    read); None for a stream (pipe, network), read in pieces of at most STREAM_PIECE bytes so that a
    header declaring more than arrives allocates at most that much beyond what arrived."""
    long_name, pax = None, {}
    while True:
        header = f.read(512)
        if header == _ZERO_BLOCK:
            return
        if len(header) < 512:
            raise tarfile.ReadError("unexpected end of data" if header or long_name or pax
                                    else "unexpected end of data (no end-of-archive block)")
        if _tar_number(header[148:156]) != sum(header[:148]) + 256 + sum(header[156:]):
            raise tarfile.ReadError("bad checksum in a header")
        kind = header[156:157]
        size = int(pax["size"]) if "size" in pax else _tar_number(header[124:136])
        padding = -size % 512
        if file_size is not None:
            if not 0 <= size <= file_size - f.tell():  # checked before reading: nothing beyond the file is allocated
                raise tarfile.ReadError(f"a member header declares {size} bytes, the file holds "
                                        f"{file_size - f.tell()} more")
            data = f.read(size)
            if padding:
                f.seek(padding, 1)
        elif size < 0:
            raise tarfile.ReadError(f"a member header declares {size} bytes")
        else:
            data = f.read(size) if size <= STREAM_PIECE else _read_pieces(f, size)
            if len(data) == size and padding and len(f.read(padding)) < padding:
                raise tarfile.ReadError("unexpected end of data")
        if len(data) < size:
            raise tarfile.ReadError("unexpected end of data")
        if kind == b"L":
            long_name = data.rstrip(b"\0").decode("utf-8", "surrogateescape")
        elif kind == b"x":
            pax = _pax_records(data)
        elif kind == b"g":
            pass
        else:
            name = pax.get("path") or long_name or header[:100].split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
            long_name, pax = None, {}
            if kind in _REGULAR_TYPES and not name.endswith("/"):
                yield name, data


def _read_pieces(f, size: int) -> bytes:
    """Up to `size` bytes of a stream, read STREAM_PIECE at a time (fewer when it ends)."""
    pieces, left = [], size
    while left:
        piece = f.read(min(left, STREAM_PIECE))
        if not piece:
            break
        pieces.append(piece)
        left -= len(piece)
    return b"".join(pieces)
