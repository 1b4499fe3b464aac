"""Where shards run: a local process pool, or Ray tasks. Both take the same calls.

``submit(stage, cfg, plan, out, index)`` runs ``labelkit.stages.base.run_shard`` and
returns a handle; ``wait_any(handles)`` returns the finished ones; ``result(handle)``
gives the ``ShardResult``. Stage names (not modules) cross process boundaries.

Worker recycling (local): long-lived PyBullet / Mesa processes leak memory and slow
down, so the pool is replaced after every ``recycle_after * workers`` shards: new
submissions wait until the running shards finish, then a fresh pool starts. (The
standard library's ``max_tasks_per_child`` deadlocks on Python 3.11 when a worker
retires while tasks are queued, so it is not used.)

Start method (local): workers start from a clean forkserver (``POOL_START_METHOD``), not
as forks of this process. A fork copies the parent's EGL context and PyBullet client
state, and a worker forked after the parent rendered blocks for good on its first
render (a notebook that renders a scene and then builds; a test session that renders
before it builds). The workers then import the stage modules themselves (measured in
BENCHMARKS.md, "pool start method").

Interrupts (local): workers ignore SIGINT, so Ctrl-C (SIGINT to the whole process
group) reaches only the parent; the caller then calls ``terminate()``, which ends the
workers at once (the shards they were writing are left unfinished, as a kill would
leave them; a rerun redoes them) instead of waiting for them.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import threading
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from labelkit.errors import ConfigError
from labelkit.orphans import exit_with_parent
from labelkit.stages import base
from labelkit.stages.base import ShardResult, StagePlan
from labelkit.stages.registry import OWN_COMMAND, REGISTRY, module_named, stage_module

POOL_START_METHOD = "forkserver"
"""How local pool workers start: from a clean forkserver, never as forks of a process
that may hold EGL or PyBullet state (see the module docstring)."""

TERMINATE_WAIT_S = 5.0
"""How long ``terminate`` waits for a worker to end after SIGTERM before SIGKILL."""


def run_shard(module: str, cfg: Any, plan: StagePlan, out: Path, index: int) -> ShardResult:
    """``labelkit.stages.base.run_shard`` of the stage module named ``module``
    (``stage_module(name).__name__``: dotted names, not modules, cross process
    boundaries, and a worker need not share the parent's registry)."""
    return base.run_shard(module_named(module), cfg, plan, out, index)


def _module_name(stage: str) -> str:
    return stage_module(stage).__name__


def worker_init(owner: int | None = None) -> None:
    """One Mesa thread per worker process: the pool provides the parallelism. The
    worker ignores SIGINT (the parent handles Ctrl-C and ends its workers) and ends
    when the pool's owner, pid ``owner`` (None: its parent), dies (``labelkit.orphans``)."""
    os.environ.setdefault("LP_NUM_THREADS", "1")
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_with_parent(parent=owner)


class InlineExecutor:
    """Runs each shard in this process at submit time (one worker, no pool)."""

    def submit(self, stage: str, cfg: Any, plan: StagePlan, out: Path, index: int) -> Future:
        handle: Future = Future()
        handle.set_result(run_shard(_module_name(stage), cfg, plan, out, index))
        return handle

    @staticmethod
    def wait_any(handles: set) -> set:
        return {h for h in handles if h.done()}

    @staticmethod
    def result(handle: Future) -> ShardResult:
        return handle.result()

    def close(self) -> None:
        pass

    def terminate(self) -> None:
        pass


def make_executor(kind: str, workers: int, address: str | None = None, **options):
    """``local`` (a process pool; inline when ``workers == 1`` and ``inline_one``) or ``ray``."""
    if kind == "ray":
        return RayExecutor(workers, address, options.get("max_retries", 3))
    if workers <= 1 and options.get("inline_one", False):
        return InlineExecutor()
    return LocalExecutor(workers, options.get("recycle_after", 8))


@contextlib.contextmanager
def _sigint_deferred():
    """Hold Ctrl-C back until the block ends, then raise it. A pool starts a worker
    inside ``submit`` and waits there for the forkserver's answer; an interrupt at that
    moment leaves a worker the pool does not know, which ``terminate`` cannot end."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught and callable(previous):
            previous(signal.SIGINT, None)  # default_int_handler: KeyboardInterrupt


def _start_forkserver(context) -> None:
    """Start the forkserver (once per process) with the stage modules imported there,
    not once per worker, and with SIGINT ignored: it and the workers forked from it
    inherit that, so Ctrl-C reaches only this process (see the module docstring)."""
    from multiprocessing import forkserver

    context.set_forkserver_preload([__name__, *REGISTRY.values(), *OWN_COMMAND.values()])
    if threading.current_thread() is not threading.main_thread():
        forkserver.ensure_running()
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        forkserver.ensure_running()
    finally:
        signal.signal(signal.SIGINT, previous)


class LocalExecutor:
    """A process pool of ``workers`` processes, replaced every ``recycle_after`` shards each."""

    def __init__(self, workers: int, recycle_after: int = 8) -> None:
        self.workers = max(1, int(workers))
        self.budget = max(1, int(recycle_after)) * self.workers
        self._pool: ProcessPoolExecutor | None = None
        self._submitted = 0
        self._queued: list[tuple[Future, tuple]] = []
        self._running: set[Future] = set()
        self._finished: list[Future] = []  # handles whose result is set, oldest first
        self._lock = threading.Lock()

    def _new_pool(self) -> ProcessPoolExecutor:
        self._submitted = 0
        context = multiprocessing.get_context(POOL_START_METHOD)
        if POOL_START_METHOD == "forkserver":
            _start_forkserver(context)
        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=context,
            initializer=worker_init,
            initargs=(os.getpid(),),  # a forkserver's worker is not this process's child
        )

    def submit(self, stage: str, cfg: Any, plan: StagePlan, out: Path, index: int) -> Future:
        handle: Future = Future()
        self._queued.append((handle, (_module_name(stage), cfg, plan, out, index)))
        self._dispatch()
        return handle

    def _dispatch(self) -> None:
        with _sigint_deferred():  # a worker's start is never cut in half (see below)
            self._dispatch_queued()

    def _dispatch_queued(self) -> None:
        while self._queued:
            if self._pool is None:
                self._pool = self._new_pool()
            if self._submitted >= self.budget:
                with self._lock:
                    busy = bool(self._running)
                if busy:
                    return  # wait for the old pool to drain before recycling it
                self._pool.shutdown(wait=True)
                self._pool = self._new_pool()
            handle, args = self._queued.pop(0)
            inner = self._pool.submit(run_shard, *args)
            self._submitted += 1
            with self._lock:
                self._running.add(inner)
            inner.add_done_callback(lambda f, h=handle, a=args: self._finish(f, h, a))

    def _finish(self, inner: Future, handle: Future, args: tuple) -> None:
        with self._lock:
            self._running.discard(inner)
        try:
            handle.set_result(inner.result())
        except BrokenProcessPool as e:  # a worker died (segfault, OOM kill)
            handle.set_result(ShardResult(args[4], error=f"worker process died: {e}"))
        except BaseException as e:  # noqa: BLE001 - a callback must not raise
            handle.set_result(ShardResult(args[4], error=f"{type(e).__name__}: {e}"))
        with self._lock:
            self._finished.append(handle)

    def wait_any(self, handles) -> set:
        """Finished handles among ``handles`` (any container), waiting for at least one.

        O(finished) per call, not O(len(handles)): a 15,000-shard build stays cheap."""
        while True:
            with self._lock:
                done = {h for h in self._finished if h in handles}
                if done:
                    self._finished = [h for h in self._finished if h not in done]
            if done:
                return done
            self._dispatch()
            with self._lock:
                inner = set(self._running)
            if inner:
                wait(inner, timeout=1.0, return_when=FIRST_COMPLETED)
            else:
                wait(handles, timeout=0.05, return_when=FIRST_COMPLETED)

    @staticmethod
    def result(handle: Future) -> ShardResult:
        return handle.result()

    def close(self) -> None:
        self._queued.clear()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def terminate(self) -> None:
        """End the workers now (SIGTERM, then SIGKILL after ``TERMINATE_WAIT_S``) without
        waiting for their shards: what an interrupted run does."""
        self._queued.clear()
        pool, self._pool = self._pool, None
        if pool is None:
            return
        procs = list((getattr(pool, "_processes", None) or {}).values())
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.join(TERMINATE_WAIT_S)
            if proc.is_alive():
                proc.kill()
                proc.join(TERMINATE_WAIT_S)


class RayExecutor:
    """Shard tasks on Ray; worker or node deaths and shard errors are retried.

    Every stage is idempotent (a shard is a pure function of config and index, committed
    atomically), so application errors are retried too (``retry_exceptions``).
    """

    def __init__(self, workers: int, address: str | None, max_retries: int) -> None:
        try:
            import ray
        except ImportError:
            from labelkit.extras import EXTRAS

            raise ConfigError(
                f"--executor ray needs the ray extra: {EXTRAS['ray'].install_hint()}"
            ) from None
        self.ray = ray
        if not ray.is_initialized():
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        self.workers = workers
        self._task = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=True)(
            _ray_shard
        )

    def submit(self, stage: str, cfg: Any, plan: StagePlan, out: Path, index: int):
        return self._task.remote(_module_name(stage), cfg, plan, str(out), index)

    def wait_any(self, handles: set) -> set:
        done, _ = self.ray.wait(list(handles), num_returns=1)
        return set(done)

    def result(self, handle) -> ShardResult:
        try:
            return self.ray.get(handle)
        except Exception as e:  # a task that exhausted its retries
            return ShardResult(index=-1, error=f"ray task failed after retries: {e}")

    def close(self) -> None:
        if self.ray.is_initialized():
            self.ray.shutdown()

    def terminate(self) -> None:
        self.close()


def _ray_shard(module: str, cfg: Any, plan: StagePlan, out: str, index: int) -> ShardResult:
    worker_init()
    result = run_shard(module, cfg, plan, Path(out), index)
    if result.error:
        # Raise so that Ray retries it; the last error is what the driver reports.
        raise RuntimeError(result.error.strip().splitlines()[-1])
    return result
