"""Pool workers that exit when the process that started them dies.

A ``ProcessPoolExecutor`` worker waits on a pipe for its next task. When its parent is
killed (``kill -9``, the OOM killer), the pipe stays open in the other workers and the
waiting worker blocks on it for good, holding its memory. Every pool of labelkit
(the local executor of ``build`` and the stages, ``cache``, the closed-loop ``eval``
and so ``study``) starts its workers with ``exit_with_parent`` as (part of) their
initializer: a daemon thread compares ``os.getppid()`` with the parent it started
under every ``PARENT_POLL_S`` seconds and ends the process (``os._exit``) once it
differs, even in the middle of a task (the task's shard is left unfinished, as a kill
of the whole group would leave it; a rerun redoes it).

A worker started by a forkserver is the forkserver's child, and the forkserver lives
as long as any worker holds its "alive" pipe, so such a worker is given the pool
owner's pid instead and watches that process (a pidfd where the platform has one,
which cannot name a reused pid; else ``kill(pid, 0)``).
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time

PARENT_POLL_S = 0.5
"""How often a worker checks that its parent is alive (a ``getppid`` call: no cost)."""

ORPHAN_EXIT_CODE = 70
"""The exit status of a worker that ended because its parent was gone."""


def exit_with_parent(poll_s: float = PARENT_POLL_S, parent: int | None = None) -> None:
    """In a pool worker: end this process as soon as its parent process is gone.

    parent: the pid of the process to outlive when it is not this one's parent (a
    forkserver's worker names the pool's owner); None: ``os.getppid()``."""
    if parent is None:
        parent = os.getppid()
        alive = lambda: os.getppid() == parent  # noqa: E731
    else:
        alive = _watcher(parent)

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if not alive():
                os._exit(ORPHAN_EXIT_CODE)

    threading.Thread(target=watch, name="labelkit-parent-watch", daemon=True).start()


def _watcher(pid: int):
    """A function that says whether process ``pid`` is still running."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return lambda: False
    except (AttributeError, OSError):  # no pidfd on this platform or kernel
        return lambda: _exists(pid)
    return lambda: not select.select([fd], [], [], 0)[0]  # readable once it has ended


def _exists(pid: int) -> bool:
    with contextlib.suppress(PermissionError):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
    return True
