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
"""

from __future__ import annotations

import os
import threading
import time

PARENT_POLL_S = 0.5
"""How often a worker checks that its parent is alive (a ``getppid`` call: no cost)."""

ORPHAN_EXIT_CODE = 70
"""The exit status of a worker that ended because its parent was gone."""


def exit_with_parent(poll_s: float = PARENT_POLL_S) -> None:
    """In a pool worker: end this process as soon as its parent process is gone."""
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(ORPHAN_EXIT_CODE)

    threading.Thread(target=watch, name="labelkit-parent-watch", daemon=True).start()
