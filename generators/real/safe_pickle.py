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

Sizes are bounded before anything is allocated. A side file describes one frame
(intrinsics 9 numbers, a pose 16, an end-effector pose 7 or 16), so every array may
hold at most ``max_elements`` elements (``MAX_ARRAY_ELEMENTS`` = 16 by default) and all
arrays together at most ``MAX_TOTAL_ELEMENTS``; the shape a pickle names is checked
against these before the array exists. ``_reconstruct`` returns a placeholder whose
``__setstate__`` checks the state's shape, dtype (plain numeric or bool: no fields, no
sub-arrays, no objects) and byte count, and only then builds the array; the placeholders
are swapped for their arrays once the stream is read. A 1 kB pickle that names a
200-million-element array is refused without allocating it.

Containers are bounded the same way. A pickle can name one list many times (its memo),
so 30 shared levels of ``x = [x, x]`` are a 1 kB file that stands for 2^30 elements.
The walk over the loaded value visits each container once (shared references stay
shared in the result) and charges every container its expanded size, the number of
entries a consumer that copies or serialises the value would visit, against
``MAX_CONTAINER_ELEMENTS``; it also refuses nesting deeper than ``MAX_DEPTH`` and a
container that holds itself. The cost of reading is so bounded by the file's size.
"""

from __future__ import annotations

import functools
import io
import pickle

import numpy as np

try:  # numpy >= 2 keeps these in numpy._core; numpy 1.x pickles name numpy.core
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray  # type: ignore[no-redef]
    from numpy.core import numeric as _numeric  # type: ignore[no-redef]

MAX_PICKLE_BYTES = 1 * 2**20
"""Larger side files are refused (a metadata pickle is a few kB: M2T2's is 829 bytes)."""

MAX_ARRAY_ELEMENTS = 16
"""Most elements one array of a side file may hold: a 4 x 4 pose (K has 9, an ee pose 7)."""

MAX_TOTAL_ELEMENTS = 4096
"""Most elements all arrays of one side file may hold together."""

MAX_CONTAINER_ELEMENTS = 65_536
"""Most entries all containers (dict items, list and tuple items) of one side file may
hold together, counted as expanded (a list reached twice counts twice). M2T2's has 12."""

MAX_DEPTH = 32
"""Deepest nesting of containers in a side file (M2T2's is 2)."""


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle asks for something other than plain data and numpy arrays."""


def _checked_dtype(*args):
    dtype = np.dtype(*args)
    if dtype.hasobject:
        raise UnsafePickleError("object dtypes are not allowed")
    return dtype


def _checked_reconstruct(budget: _Budget, subtype, shape=(0,), dtype=b"b", *rest):
    if subtype is not np.ndarray:
        raise UnsafePickleError(f"array subclass {getattr(subtype, '__name__', subtype)!r}")
    budget.take(_shape_size(shape), "an array")
    return _PendingArray(budget)


def _shape_size(shape: object) -> int:
    """Elements of ``shape`` (a tuple of non-negative ints); refuses anything else."""
    if isinstance(shape, int) and not isinstance(shape, bool):
        shape = (shape,)
    if not isinstance(shape, tuple) or len(shape) > 8:
        raise UnsafePickleError(f"array shape {shape!r} is not a tuple of at most 8 ints")
    n = 1
    for d in shape:
        if not isinstance(d, int) or isinstance(d, bool) or d < 0:
            raise UnsafePickleError(f"array shape {shape!r} is not a tuple of non-negative ints")
        n *= d
    return n


def _plain_dtype(dtype: object) -> np.dtype:
    if not isinstance(dtype, np.dtype):
        raise UnsafePickleError(f"array dtype {dtype!r} is not a numpy dtype")
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
        raise UnsafePickleError(f"array dtype {dtype} is not a plain number type")
    if dtype.kind not in "biufc":
        raise UnsafePickleError(f"array dtype {dtype} is not a plain number type")
    return dtype


class _Budget:
    """Elements left to the arrays of the stream being read (one per ``load_restricted``)."""

    def __init__(self, max_elements: int, max_total: int) -> None:
        self.max_elements, self.left = int(max_elements), int(max_total)

    def take(self, n: int, what: str) -> None:
        if n > self.max_elements:
            raise UnsafePickleError(
                f"{what} of {n} elements is larger than a frame's side data allows "
                f"({self.max_elements})"
            )
        if n > self.left:
            raise UnsafePickleError("the arrays hold more elements than a frame's side data allows")
        self.left -= n


class _PendingArray:
    """What ``_reconstruct`` returns: the array is built by ``__setstate__`` once its
    shape, dtype and bytes are checked (``load_restricted`` swaps in ``.array``)."""

    __slots__ = ("array", "budget")

    def __init__(self, budget: _Budget) -> None:
        self.array: np.ndarray | None = None
        self.budget = budget

    def __setstate__(self, state: object) -> None:
        if self.array is not None:
            raise UnsafePickleError("an array's state was set twice")
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise UnsafePickleError("an array state is not (version, shape, dtype, fortran, data)")
        shape, dtype, fortran, raw = state[-4:]
        n = _shape_size(shape)
        self.budget.take(n, "an array")
        dtype = _plain_dtype(dtype)
        if not isinstance(raw, (bytes, bytearray)) or len(raw) != n * dtype.itemsize:
            raise UnsafePickleError("an array's data does not match its shape and dtype")
        order = "F" if fortran else "C"
        self.array = np.frombuffer(bytes(raw), dtype=dtype).reshape(shape, order=order).copy()


def _checked_scalar(dtype, *args):
    if not isinstance(dtype, np.dtype) or dtype.hasobject:
        raise UnsafePickleError("numpy scalars of object dtype are not allowed")
    return _multiarray.scalar(dtype, *args)


def _checked_frombuffer(budget: _Budget, buf, dtype, shape, order):
    if not isinstance(dtype, np.dtype) or dtype.hasobject:
        raise UnsafePickleError("object dtypes are not allowed")
    budget.take(_shape_size(shape), "an array")
    _plain_dtype(dtype)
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


_BUDGETED = ("_reconstruct", "_frombuffer")
"""Allowed globals that allocate an array: bound to the stream's ``_Budget``."""


class _Restricted(pickle.Unpickler):
    def __init__(self, file, budget: _Budget) -> None:
        super().__init__(file)
        self.budget = budget

    def find_class(self, module: str, name: str):
        if name in _MODULES.get(module, ()):
            fn = _ALLOWED[name]
            return functools.partial(fn, self.budget) if name in _BUDGETED else fn
        raise UnsafePickleError(f"{module}.{name} is not plain data")


_PLAIN = (str, int, float, bool, bytes, type(None), np.generic)


class _Walk:
    """One walk over a loaded value: swaps placeholders for arrays, visits each container
    once (``done``: id -> (checked value, expanded size)) and charges expanded sizes
    against ``left``."""

    def __init__(self, max_entries: int) -> None:
        self.left = int(max_entries)
        self.done: dict[int, tuple[object, int]] = {}
        self.open: set[int] = set()

    def charge(self, n: int) -> None:
        self.left -= n
        if self.left < 0:
            raise UnsafePickleError(
                "the containers hold more entries than a frame's side data allows "
                f"({MAX_CONTAINER_ELEMENTS}, counting shared ones each time they appear)"
            )

    def check(self, value: object, depth: int = 0) -> tuple[object, int]:
        """(``value`` checked, its expanded entry count); refuses anything not plain."""
        if isinstance(value, _PendingArray):
            if value.array is None:
                raise UnsafePickleError("an array without data")
            return value.array, 0
        if isinstance(value, np.ndarray):
            if value.dtype.hasobject:
                raise UnsafePickleError("object arrays are not allowed")
            return value, 0
        if not isinstance(value, (dict, list, tuple)):
            if not isinstance(value, _PLAIN):
                raise UnsafePickleError(f"a {type(value).__name__} is not plain data")
            return value, 0
        if depth >= MAX_DEPTH:
            raise UnsafePickleError(f"nested deeper than {MAX_DEPTH} levels")
        key = id(value)
        if key in self.done:
            checked, size = self.done[key]
            self.charge(size)
            return checked, size
        if key in self.open:
            raise UnsafePickleError(f"a {type(value).__name__} that holds itself")
        self.open.add(key)
        items = value.items() if isinstance(value, dict) else ((v,) for v in value)
        parts, size = [], 0
        for item in items:
            self.charge(1)
            size += 1
            checked_item = []
            for part in item:
                checked_part, n = self.check(part, depth + 1)
                checked_item.append(checked_part)
                size += n
            parts.append(checked_item)
        self.open.discard(key)
        if isinstance(value, dict):
            checked = {k: v for k, v in parts}
        else:
            checked = type(value)(p for (p,) in parts)
        self.done[key] = (checked, size)
        return checked, size


def load_restricted(
    data: bytes,
    max_elements: int = MAX_ARRAY_ELEMENTS,
    max_total: int = MAX_TOTAL_ELEMENTS,
) -> object:
    """Unpickle ``data`` allowing only plain data and numpy arrays (see the module docstring).

    max_elements: most elements of one array; max_total: of all arrays together. Both
    are checked before an array is allocated.
    """
    if len(data) > MAX_PICKLE_BYTES:
        raise UnsafePickleError(f"{len(data)} bytes is more than {MAX_PICKLE_BYTES}")
    try:
        value = _Restricted(io.BytesIO(data), _Budget(max_elements, max_total)).load()
        return _Walk(MAX_CONTAINER_ELEMENTS).check(value)[0]
    except UnsafePickleError:
        raise
    except Exception as exc:  # a malformed stream raises many kinds; all mean "not readable"
        raise UnsafePickleError(f"not a readable pickle ({type(exc).__name__}: {exc})") from exc
