"""A restricted unpickler for pickled camera files (e.g. Human3.6M camera dicts).

Admits only plain containers (dict, list, tuple, set, str, bytes, numbers, bool, None) and numpy
arrays / dtypes / scalars. Any other global (a class, a function such as os.system) is refused with
pickle.UnpicklingError naming the file and the global, before anything is called.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

_ALLOWED: frozenset[tuple[str, str]] = frozenset({
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),  # protocol 5
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("collections", "OrderedDict"),
    ("_codecs", "encode"),  # Python 2 pickles of numpy arrays store their buffer through it
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"), ("builtins", "bytearray"),
    ("__builtin__", "set"), ("__builtin__", "frozenset"), ("__builtin__", "complex"), ("__builtin__", "bytearray"),
})


class RestrictedUnpickler(pickle.Unpickler):
    """pickle.Unpickler whose find_class admits only numpy arrays and plain containers."""

    def __init__(self, file, source: str = "<bytes>", **kwargs):
        super().__init__(file, **kwargs)
        self.source = source

    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(
            f"{self.source}: refusing to unpickle {module}.{name}: only numpy arrays and plain containers "
            f"(dict, list, tuple, str, numbers) are allowed; convert the file to .json or .npz")


def loads(data: bytes, source: str = "<bytes>", encoding: str = "latin1") -> Any:
    """Unpickle bytes with the restrictions above (latin1 so Python 2 numpy pickles load).
    Every failure is a pickle.UnpicklingError whose message starts with `source`."""
    try:
        return RestrictedUnpickler(io.BytesIO(data), source=source, encoding=encoding).load()
    except pickle.UnpicklingError as e:
        if str(e).startswith(source):
            raise
        raise pickle.UnpicklingError(f"{source}: not a readable pickle: {e}") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError) as e:
        raise pickle.UnpicklingError(f"{source}: not a readable pickle: {e}") from None


def load(path: str | Path, encoding: str = "latin1") -> Any:
    """Unpickle a file with the restrictions above; errors name the file."""
    path = Path(path)
    return loads(path.read_bytes(), source=str(path), encoding=encoding)
