"""One owned PyBullet client, and the quaternion boundary.

``BulletClient`` binds every pybullet call to its own ``physicsClientId`` so no
call ever reaches pybullet's global default client (several scenes may live in
one process). Records use xyzw quaternions, which is also pybullet's order, so
``to_pb_quat`` / ``from_pb_quat`` are identities kept as the single named place
where the convention is crossed.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import importlib.util
import os
import pkgutil
import sys
from collections.abc import Callable
from typing import Any


@contextlib.contextmanager
def quiet_stdout():
    """Silence C-level writes to stdout and stderr while pybullet loads or unloads the EGL
    plugin (about ten lines per client) or prints its build time on import."""
    streams = [s for s in (sys.stdout, sys.stderr) if s is not None]
    fds = []
    for stream in streams:
        stream.flush()
        with contextlib.suppress(AttributeError, OSError, ValueError):
            fds.append(stream.fileno())  # captured streams have no file descriptor
    saved = [os.dup(fd) for fd in fds]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(devnull, fd)
        yield
    finally:
        _libc_flush()  # C stdio buffers when stdout is a pipe: flush into /dev/null first
        for fd, old in zip(fds, saved, strict=True):
            os.dup2(old, fd)
            os.close(old)
        os.close(devnull)


def _libc_flush() -> None:
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).fflush(None)


with quiet_stdout():  # pybullet prints its build time on import
    import pybullet

RENDERER_EGL = "egl"
RENDERER_TINY = "tiny"


class BulletClient:
    """A pybullet connection owned by one object; ``client.loadURDF(...)`` etc.

    Use as a context manager or call ``close()``; ``renderer`` is ``"egl"`` when the
    EGL plugin loaded (it must load before any body exists), else ``"tiny"``.
    """

    def __init__(self, renderer: str = "auto") -> None:
        if renderer not in ("auto", RENDERER_EGL, RENDERER_TINY):
            raise ValueError(f"renderer must be 'auto', 'egl' or 'tiny', got {renderer!r}")
        self._bound_names: list[str] = []
        self._id = pybullet.connect(pybullet.DIRECT)
        self._plugin = -1
        self.renderer = RENDERER_TINY
        if renderer in ("auto", RENDERER_EGL):
            self._plugin = _load_egl(self._id)
            if self._plugin >= 0:
                self.renderer = RENDERER_EGL
            elif renderer == RENDERER_EGL:
                self.close()
                raise RuntimeError(
                    "the PyBullet EGL renderer did not load; install libegl1 libegl-mesa0 "
                    "libgl1-mesa-dri, or use renderer='tiny'"
                )

    @property
    def client_id(self) -> int:
        return self._id

    @property
    def render_flag(self) -> int:
        """The ``renderer=`` argument for ``getCameraImage``."""
        if self.renderer == RENDERER_EGL:
            return pybullet.ER_BULLET_HARDWARE_OPENGL
        return pybullet.ER_TINY_RENDERER

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        attr = getattr(pybullet, name)
        if not callable(attr):
            return attr
        bound = _bind(attr, self._id)
        if name == "getCameraImage" and self.renderer == RENDERER_EGL:
            bound = _quiet(bound)
        # Cached on the instance: hot loops (settling calls getBaseVelocity per body per
        # step) then skip re-binding; ``close`` drops the cache with the connection.
        self.__dict__[name] = bound
        self._bound_names.append(name)
        return bound

    def on_step(self, callback: Callable[[int], None] | None, every: int = 1) -> None:
        """Call ``callback(n)`` after every ``every``-th ``stepSimulation`` of this client,
        ``n`` being the steps run since it was installed; ``None`` removes it.

        The hook replaces the cached bound ``stepSimulation`` of this instance, so code
        that looks the method up on the client (``client.stepSimulation()``) sees it;
        without a hook the method is the plain bound pybullet call and costs nothing.
        """
        self.__dict__.pop("stepSimulation", None)
        if callback is None:
            return
        if not (isinstance(every, int) and every > 0):
            raise ValueError(f"every must be a positive integer, got {every!r}")
        step = _bind(pybullet.stepSimulation, self._id)
        count = 0

        def stepped(*args: Any, **kwargs: Any) -> Any:
            nonlocal count
            out = step(*args, **kwargs)
            count += 1
            if count % every == 0:
                callback(count)
            return out

        self.__dict__["stepSimulation"] = stepped
        if "stepSimulation" not in self._bound_names:
            self._bound_names.append("stepSimulation")

    def close(self) -> None:
        for name in self.__dict__.pop("_bound_names", []):
            self.__dict__.pop(name, None)
        self._bound_names = []
        if self._id >= 0:
            if self._plugin >= 0:
                with quiet_stdout():
                    pybullet.unloadPlugin(self._plugin, physicsClientId=self._id)
            with quiet_stdout():
                pybullet.disconnect(physicsClientId=self._id)
            self._id = -1

    def __enter__(self) -> BulletClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        with contextlib.suppress(Exception):
            self.close()


def _quiet(fn: Callable) -> Callable:
    """``fn`` with C-level stdout silenced: the EGL plugin prints its GL vendor
    ("ven = ...") on early renders of a client, not only the first (a few microseconds
    per call, against tens of milliseconds per render)."""

    @functools.wraps(fn)
    def call(*args: Any, **kwargs: Any) -> Any:
        with quiet_stdout():
            return fn(*args, **kwargs)

    return call


def _bind(fn: Callable, client_id: int) -> Callable:
    @functools.wraps(fn)
    def call(*args: Any, **kwargs: Any) -> Any:
        kwargs.setdefault("physicsClientId", client_id)
        return fn(*args, **kwargs)

    return call


def _egl_plugin_path() -> str | None:
    spec = importlib.util.find_spec("eglRenderer")
    if spec is not None and spec.origin:
        return spec.origin
    loader = pkgutil.get_loader("eglRenderer")  # Python < 3.12 finds it this way
    return None if loader is None else loader.get_filename()


def _load_egl(client_id: int) -> int:
    path = _egl_plugin_path()
    if path is None:
        return -1
    with quiet_stdout():
        return pybullet.loadPlugin(path, "_eglRendererPlugin", physicsClientId=client_id)


def to_pb_quat(q_xyzw) -> list[float]:
    """Record quaternion (xyzw) -> pybullet quaternion (also xyzw)."""
    return [float(x) for x in q_xyzw]


def from_pb_quat(q) -> tuple[float, float, float, float]:
    """pybullet quaternion (xyzw) -> record quaternion (xyzw)."""
    return tuple(float(x) for x in q)
