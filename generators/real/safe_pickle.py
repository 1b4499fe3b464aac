"""A restricted unpickler for side files of published datasets (M2T2's ``meta_data.pkl``).

A pickle can run any code when it is loaded. ``load_restricted`` allows only what plain
data needs: dicts, lists, tuples, strings, numbers, booleans, None, and numpy arrays
and scalars of non-object dtypes. Any other global (a function, a class, ``os.system``)
and any object dtype is refused with ``UnsafePickleError`` before it is called.

numpy pickles an array as ``_reconstruct(ndarray, shape, b"b")`` plus a ``dtype`` and a
state; these three names (from ``numpy.core`` or ``numpy._core``, and ``scalar`` /
``_frombuffer`` for scalars and protocol-5 buffers, and ``_codecs.encode`` with which
protocol 2 stores bytes) are the only globals resolved, each through a wrapper that
checks its arguments.
"""

from __future__ import annotations

import io
import pickle

import numpy as np

try:  # numpy >= 2 keeps these in numpy._core; numpy 1.x pickles name numpy.core
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray  # type: ignore[no-redef]
    from numpy.core import numeric as _numeric  # type: ignore[no-redef]

MAX_PICKLE_BYTES = 16 * 2**20
"""Larger side files are refused (a metadata pickle is a few kB)."""


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle asks for something other than plain data and numpy arrays."""


def _checked_dtype(*args):
    dtype = np.dtype(*args)
    if dtype.hasobject:
        raise UnsafePickleError("object dtypes are not allowed")
    return dtype


def _checked_reconstruct(subtype, *args):
    if subtype is not np.ndarray:
        raise UnsafePickleError(f"array subclass {getattr(subtype, '__name__', subtype)!r}")
    return _multiarray._reconstruct(subtype, *args)


def _checked_scalar(dtype, *args):
    if not isinstance(dtype, np.dtype) or dtype.hasobject:
        raise UnsafePickleError("numpy scalars of object dtype are not allowed")
    return _multiarray.scalar(dtype, *args)


def _checked_frombuffer(buf, dtype, shape, order):
    if not isinstance(dtype, np.dtype) or dtype.hasobject:
        raise UnsafePickleError("object dtypes are not allowed")
    return _numeric._frombuffer(buf, dtype, shape, order)


def _checked_encode(text, encoding="utf-8"):
    """Protocol 2 writes bytes as ``_codecs.encode(str, "latin1")``; nothing else is allowed."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise UnsafePickleError("_codecs.encode is allowed only for latin1 bytes")
    return text.encode("latin1")


_ALLOWED = {
    "encode": _checked_encode,
    "_reconstruct": _checked_reconstruct,
    "ndarray": np.ndarray,
    "dtype": _checked_dtype,
    "scalar": _checked_scalar,
    "_frombuffer": _checked_frombuffer,
}
_MODULES = {
    "numpy": ("ndarray", "dtype"),
    "numpy.core.multiarray": ("_reconstruct", "scalar"),
    "numpy._core.multiarray": ("_reconstruct", "scalar"),
    "numpy.core.numeric": ("_frombuffer",),
    "numpy._core.numeric": ("_frombuffer",),
    "_codecs": ("encode",),
}


class _Restricted(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if name in _MODULES.get(module, ()):
            return _ALLOWED[name]
        raise UnsafePickleError(f"{module}.{name} is not plain data")


_PLAIN = (str, int, float, bool, bytes, type(None), np.generic)


def _check_tree(value: object, depth: int = 0) -> None:
    if depth > 32:
        raise UnsafePickleError("nested deeper than 32 levels")
    if isinstance(value, np.ndarray):
        if value.dtype.hasobject:
            raise UnsafePickleError("object arrays are not allowed")
    elif isinstance(value, dict):
        for key, item in value.items():
            _check_tree(key, depth + 1)
            _check_tree(item, depth + 1)
    elif isinstance(value, (list, tuple)):
        for item in value:
            _check_tree(item, depth + 1)
    elif not isinstance(value, _PLAIN):
        raise UnsafePickleError(f"a {type(value).__name__} is not plain data")


def load_restricted(data: bytes) -> object:
    """Unpickle ``data`` allowing only plain data and numpy arrays (see the module docstring)."""
    if len(data) > MAX_PICKLE_BYTES:
        raise UnsafePickleError(f"{len(data)} bytes is more than {MAX_PICKLE_BYTES}")
    try:
        value = _Restricted(io.BytesIO(data)).load()
    except UnsafePickleError:
        raise
    except Exception as exc:  # a malformed stream raises many kinds; all mean "not readable"
        raise UnsafePickleError(f"not a readable pickle ({type(exc).__name__}: {exc})") from exc
    _check_tree(value)
    return value
