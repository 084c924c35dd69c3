"""A restricted unpickler for pickled camera files (e.g. Human3.6M camera dicts).

Admits only plain containers (dict, list, tuple, set, str, bytes, numbers, bool, None) and numpy
arrays / dtypes / scalars of plain (non-object, unstructured) types. Any other global (a class, a function
such as os.system) is refused with pickle.UnpicklingError naming the file and the global, before anything
is called. What it builds is capped: arrays, scalars and bytearrays made from a size (not from bytes in the
file) total at most MAX_BUILT bytes beyond the file's size; numpy's own __setstate__ sees only an array state
whose data bytes are all present and a dtype state that changes nothing but the byte order.
"""

from __future__ import annotations

import io
import math
import pickle
from pathlib import Path
from typing import Any

import numpy as np

MAX_BUILT = 1 << 20  # bytes beyond the file's size that the allowed calls may allocate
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
_LATIN1 = ("latin1", "latin-1", "iso-8859-1")


class _NDArray:
    """What the unpickler gives for the global numpy.ndarray: only _reconstruct takes it (no direct call)."""


class RestrictedUnpickler(pickle._Unpickler):  # the Python implementation: its BUILD opcode can be checked
    """pickle.Unpickler whose find_class admits only numpy arrays and plain containers, each global a checked
    call (never a class pickle could instantiate itself), and whose BUILD admits only numpy array and dtype
    states that are safe to apply."""

    def __init__(self, file, source: str = "<bytes>", budget: int = MAX_BUILT, **kwargs):
        super().__init__(file, **kwargs)
        self.source, self.budget = source, budget

    def _refuse(self, what: str):
        raise pickle.UnpicklingError(f"{self.source}: refusing to unpickle {what}: only numpy arrays of plain "
                                     f"values and plain containers (dict, list, tuple, str, numbers) are allowed; "
                                     f"convert the file to .json or .npz")

    def _spend(self, nbytes: int, what: str) -> None:
        if not 0 <= nbytes <= self.budget:
            raise pickle.UnpicklingError(f"{self.source}: refusing to build {what} of {nbytes} bytes (at most "
                                         f"{self.budget} more; the file's size sets the cap)")
        self.budget -= nbytes

    def _plain_dtype(self, dtype: Any) -> np.dtype:
        if not isinstance(dtype, np.dtype) or dtype.hasobject or dtype.names or dtype.subdtype:
            self._refuse(f"an object or structured dtype ({dtype!r})")
        return dtype

    def find_class(self, module: str, name: str):
        if (module, name) not in _ALLOWED:
            self._refuse(f"{module}.{name}")
        target = super().find_class(module, name)
        calls = {"_reconstruct": self._reconstruct, "scalar": self._scalar, "ndarray": _NDArray,
                 "dtype": self._dtype, "bytearray": self._bytearray, "encode": self._encode}
        return calls.get(name, lambda *args: target(*args))

    def _reconstruct(self, subtype, shape, typecode):
        if subtype is not _NDArray:
            self._refuse(f"an array of type {subtype!r}")
        dtype = self._plain_dtype(np.dtype(typecode))
        self._spend(math.prod(shape) * dtype.itemsize, "an array")
        return np.ndarray(shape, dtype)

    def _scalar(self, dtype, data):
        self._spend(self._plain_dtype(dtype).itemsize, "a scalar")
        return np.frombuffer(data.encode("latin1") if isinstance(data, str) else data, dtype, 1)[0]

    def _dtype(self, spec, align=False, copy=True):
        return self._plain_dtype(np.dtype(spec, align, True))  # a copy: BUILD sets its byte order, not a shared one

    def _bytearray(self, source=b"", *args):
        if isinstance(source, int):
            self._spend(source, "a bytearray")
        return bytearray(source, *args)

    def _encode(self, text, encoding="utf-8", errors="strict"):
        if encoding not in _LATIN1:
            self._refuse(f"_codecs.encode to {encoding!r}")
        return text.encode(encoding, errors)

    def load_build(self):
        inst, state = self.stack[-2], self.stack[-1]
        if isinstance(inst, np.dtype):  # (3, byteorder, subarray, names, fields, elsize, alignment, flags)
            if not (isinstance(state, tuple) and len(state) == 8 and state[1] in ("<", ">", "|", "=")
                    and state[2:5] == (None, None, None) and state[5] in (-1, inst.itemsize)
                    and state[6] in (-1, inst.alignment) and state[7] == inst.flags):
                self._refuse(f"a dtype state other than a byte order ({state!r:.80})")
        elif isinstance(inst, np.ndarray):  # ([version,] shape, dtype, fortran, raw data)
            shape, dtype, _, data = state[-4:] if isinstance(state, tuple) and len(state) in (4, 5) else (0,) * 4
            if not (isinstance(shape, tuple) and isinstance(data, (bytes, str))):
                self._refuse(f"an array state {state!r:.80}")
            if len(data) != math.prod(shape) * self._plain_dtype(dtype).itemsize:
                self._refuse(f"an array of {shape} {dtype} from {len(data)} data bytes")
        else:
            self._refuse(f"the state of a {type(inst).__name__}")
        super().load_build()

    dispatch = {**pickle._Unpickler.dispatch, pickle.BUILD[0]: load_build}


def loads(data: bytes, source: str = "<bytes>", encoding: str = "latin1") -> Any:
    """Unpickle bytes with the restrictions above (latin1 so Python 2 numpy pickles load).
    Every failure is a pickle.UnpicklingError whose message starts with `source`."""
    try:
        return RestrictedUnpickler(io.BytesIO(data), source=source, budget=len(data) + MAX_BUILT,
                                   encoding=encoding).load()
    except pickle.UnpicklingError as e:
        if str(e).startswith(source):
            raise
        raise pickle.UnpicklingError(f"{source}: not a readable pickle: {e}") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, OverflowError) as e:
        raise pickle.UnpicklingError(f"{source}: not a readable pickle: {e}") from None


def load(path: str | Path, encoding: str = "latin1") -> Any:
    """Unpickle a file with the restrictions above; errors name the file."""
    path = Path(path)
    return loads(path.read_bytes(), source=str(path), encoding=encoding)

