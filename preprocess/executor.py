"""Where the pipeline's tasks run: a local process pool, a Dask cluster, or this process.

``make_executor`` gives a ``concurrent.futures.Executor``: a process pool by default
(``--workers N``); a Dask cluster's executor with ``--scheduler ADDRESS``
(``distributed.Client(address).get_executor()``; the cache folder must be visible to the
workers); ``workers=1`` runs everything in this process (``SerialExecutor``).

Pool workers die with their parent: killed with ``kill -9``, the pipeline leaves no orphan
workers behind (on Linux the kernel kills them, ``PR_SET_PDEATHSIG``; elsewhere a watchdog
thread in each worker exits once its parent is gone).

Tasks run through ``run_task``: the project's errors come back as a picklable ``Failure``
(a Dask worker or a pool cannot always unpickle an exception with custom arguments), which
``Failure.raise_`` raises again in the caller.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass

from adaptlps.shared.errors import AdaptLPSError, ConfigError, DataError

# Seconds between the watchdog's checks that a worker's parent is still alive.
PARENT_POLL_S = 0.5
_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


class SerialExecutor(Executor):
    """Runs each task at submission, in this process (``--workers 1``, tests, debugging)."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        """Run ``fn`` now; its result or exception is in the returned future."""
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as e:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(e)
        # KeyboardInterrupt and SystemExit propagate at once: Ctrl-C stops the run here.
        return future


@contextmanager
def make_executor(workers: int = 2, scheduler: str | None = None):
    """The executor to run on: a Dask cluster's, a process pool, or serial.

    Args:
        workers: processes of the local pool (1: serial, in this process).
        scheduler: a Dask scheduler address ("tcp://host:8786"); needs dask.distributed.

    Yields:
        The executor; it is shut down (the pool's workers joined) on leaving the context.
    """
    if scheduler:
        try:
            from distributed import Client
        except ImportError:
            raise ConfigError(
                "--scheduler needs dask.distributed: pip install adaptlps[dask]"
            ) from None
        client = Client(scheduler)
        try:
            yield client.get_executor()
        finally:
            client.close()
        return
    if workers <= 1:
        yield SerialExecutor()
        return
    # spawn, not fork: zarr runs an asyncio loop in a thread, which a forked child inherits dead.
    ctx = multiprocessing.get_context("spawn")
    # The variables must be set before a worker imports numpy (at unpickling its first task).
    old = {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    for v in old:
        os.environ.setdefault(v, "1")
    try:
        with ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(),)
        ) as pool:
            yield pool
    finally:
        for v, value in old.items():
            if value is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = value


def _worker_init(parent_pid: int) -> None:
    """Set up a pool worker: one BLAS thread, and death with the parent process."""
    # One BLAS/OpenMP thread per worker process: the pool already uses every core, and idle
    # BLAS threads spinning on a shared machine slow everything else down.
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")
    die_with_parent(parent_pid)


def die_with_parent(parent_pid: int) -> None:
    """End this process as soon as ``parent_pid`` (its parent) is gone.

    A pool's workers otherwise outlive a parent killed with SIGKILL: nothing is left to shut
    the pool down, and each worker waits on its call queue forever. On Linux the kernel sends
    SIGKILL at the parent's death (``prctl(PR_SET_PDEATHSIG)``); everywhere a daemon thread
    also polls the parent's pid and exits the process once it changed (reparented: the parent
    is gone). The kernel's signal follows the parent *thread* that started the worker: a pool
    starts its workers from the thread that submits, so submit from a thread that outlives
    the pool (the pipeline submits from the caller's).

    Args:
        parent_pid: the pid of the process that started this one.
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no libc prctl: the watchdog
            pass
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)
    threading.Thread(
        target=_watch_parent, args=(parent_pid,), name="adaptlps-parent-watchdog", daemon=True
    ).start()


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    # os._exit, not sys.exit: the worker's main thread is blocked on its call queue.
    os._exit(1)


def run_task(fn: Callable, *args):
    """Run a stage task; the project's errors travel back as a ``Failure`` (picklable)."""
    try:
        return fn(*args)
    except DataError as e:
        return Failure("DataError", (e.where, e.problem))
    except AdaptLPSError as e:
        return Failure(type(e).__name__, (str(e),))


@dataclass(frozen=True)
class Timed:
    """A task's outcome (its result or ``Failure``) and the CPU seconds it cost."""

    result: object
    cpu_s: float


def run_timed(fn: Callable, *args) -> Timed:
    """``run_task``, and the CPU time of this process (every thread) while it ran.

    Exact where the process runs one task at a time, as a pool worker or this process does
    (the stages' own threads, zarr's and the map's, are counted); a Dask worker running tasks
    on several threads at once counts their time in each.
    """
    cpu = time.process_time()
    result = run_task(fn, *args)
    return Timed(result, time.process_time() - cpu)


@dataclass(frozen=True)
class Failure:
    """A project error raised by a task, as plain data: its type's name and arguments."""

    kind: str
    args: tuple

    def raise_(self):
        """Raise the error again (as DataError, ConfigError or AdaptLPSError)."""
        if self.kind == "DataError":
            raise DataError(*self.args)
        if self.kind == "ConfigError":
            raise ConfigError(*self.args)
        raise AdaptLPSError(*self.args)
