"""Where frames run: in this process, in worker processes, or on a Dask cluster."""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import time
import warnings
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from o3d_fluidsurf.errors import InputError, InputTypeError, InputWarning, Interrupted, show_warning_line
from o3d_fluidsurf.kernels.runtime import thread_env
from o3d_fluidsurf.sequence.frames import FrameResult
from o3d_fluidsurf.sequence.stages import (
    FrameTask,
    ModelRef,
    done_result,
    failed_result,
    interrupt_in,
    portable,
    read_frame,
    read_stage,
    reconstruct_stage,
    write_stage,
)
from o3d_fluidsurf.sequence.watchdog import PARENT_ENV, die_with_parent

__all__ = [
    "FrameExecutor",
    "FrameTask",
    "Future",
    "ModelRef",
    "check_executor_args",
    "default_threads",
    "make_executor",
    "portable",
    "process_frame",
    "read_frame",
]


# Per worker process: the torch thread count its executor chose.
_WORKER_THREADS: int | None = None


# In a worker process: whether a frame is running (SIGTERM then unwinds it, removing its
# staged outputs, before the worker exits; between frames it exits at once).
_IN_WORKER = [False]
_IN_FRAME = [False]


def _on_sigterm(signum: int, _frame: Any) -> None:
    if _IN_FRAME[0]:
        _IN_FRAME[0] = False  # a second signal exits at once
        raise Interrupted(signum)
    os._exit(128 + signum)


def _worker_init(threads: int, parent: int) -> None:
    """Initializer of spawned worker processes: cap every thread pool before it starts;
    end with the parent; SIGTERM removes the frame's staged outputs and exits."""
    global _WORKER_THREADS
    _WORKER_THREADS = threads
    _IN_WORKER[0] = True
    # the parent checked the voxel size against the first frame and said what there was to say
    warnings.simplefilter("ignore", InputWarning)
    warnings.showwarning = show_warning_line  # as the command line says them
    # Ctrl-C reaches the whole process group: the parent decides, and stops the workers
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)
    die_with_parent(parent)
    os.environ.update(thread_env(threads))
    if "numba" in sys.modules:
        # Importing this initializer imported numba with the default thread count. numba
        # rereads NUMBA_* at its next compile and refuses a new thread count once its
        # threads run: apply the cap now, before any kernel launches them.
        import numba

        from o3d_fluidsurf.kernels.runtime import THREADING_LAYER

        os.environ.setdefault("NUMBA_THREADING_LAYER", THREADING_LAYER)
        numba.core.config.reload_config()


def default_threads() -> int | None:
    """Torch threads for a frame whose task names none: the worker's share of the cores, or None."""
    if _WORKER_THREADS is not None:
        return _WORKER_THREADS
    try:  # inside a Dask worker: share the machine's cores among its task threads
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return None
    return max(1, (os.cpu_count() or 1) // max(1, int(worker.state.nthreads)))


def process_frame(task: FrameTask) -> FrameResult:
    """Read, reconstruct and write one frame, one stage after the other (the stages of
    :mod:`o3d_fluidsurf.sequence.stages`); every failure becomes a failed result."""
    t0 = time.perf_counter()
    n: int | None = None
    _IN_FRAME[0] = _IN_WORKER[0]
    try:
        data = read_stage(task)
        n = data.count
        threads = task.threads if task.threads is not None else default_threads()
        surface = reconstruct_stage(task, data, threads)
        written = write_stage(task, data, surface)
    except Interrupted as exc:
        if _IN_WORKER[0]:  # the staged outputs are gone (the with-blocks unwound): leave
            os._exit(128 + exc.signum)
        raise
    except Exception as exc:
        signalled = interrupt_in(exc)
        if signalled is None:
            return failed_result(task, exc, n, time.perf_counter() - t0)
        if _IN_WORKER[0]:
            os._exit(128 + signalled.signum)
        raise Interrupted(signalled.signum) from exc
    finally:
        _IN_FRAME[0] = False
    return done_result(task, data, surface, written, time.perf_counter() - t0)


# ------------------------------------------------------------------------- executors
class Future(Protocol):
    def result(self) -> FrameResult: ...


class FrameExecutor:
    """Where the per-frame function runs: this process (the base class), or a subclass.

    Attributes
    ----------
    workers : int, frames computed at the same time.
    threads : int or None, torch threads per frame (None: the worker decides).
    description : str, for the log.
    """

    workers = 1

    def __init__(self, threads: int | None = None) -> None:
        self.threads = threads
        self.description = "in this process" + (f", {threads} torch threads" if threads else "")

    def submit(self, fn: Callable[[FrameTask], FrameResult], task: FrameTask) -> Future:
        """Start ``fn(task)``; the inline executor runs it when the result is asked for."""
        return _Deferred(fn, self.with_threads(task))

    def with_threads(self, task: FrameTask) -> FrameTask:
        """The task with this executor's thread count, unless the task has its own."""
        if task.threads is None and self.threads is not None:
            return dataclasses.replace(task, threads=self.threads)
        return task

    def close(self, cancel: bool = False) -> None:
        """Release the workers; ``cancel``: stop running frames at once (their outputs are atomic)."""

    def __enter__(self) -> FrameExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(cancel=exc[0] is not None)


class _Deferred:
    def __init__(self, fn: Callable[[FrameTask], FrameResult], task: FrameTask) -> None:
        self.fn, self.task = fn, task

    def result(self) -> FrameResult:
        return self.fn(self.task)


class _ProcessExecutor(FrameExecutor):
    def __init__(self, jobs: int, threads: int | None) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        threads = threads if threads is not None else max(1, (os.cpu_count() or 1) // jobs)
        super().__init__(threads)
        self.workers = jobs
        # spawn, not fork: torch's and OpenMP's thread pools do not survive a fork
        self.pool = ProcessPoolExecutor(
            max_workers=jobs,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_init,
            initargs=(threads, os.getpid()),
        )
        self.description = f"on {jobs} worker processes × {threads} torch thread{'s' if threads > 1 else ''}"

    def submit(self, fn: Callable[[FrameTask], FrameResult], task: FrameTask) -> Future:
        return self.pool.submit(fn, self.with_threads(task))

    def close(self, cancel: bool = False) -> None:
        if not cancel:
            self.pool.shutdown(wait=True)
            return
        self.pool.shutdown(wait=False, cancel_futures=True)
        terminate = getattr(self.pool, "terminate_workers", None)  # Python ≥ 3.14
        if terminate is not None:
            terminate()
            return
        # Before 3.14 there is no public way to stop a running worker, and waiting could
        # take a whole frame; killing is safe because every output is written atomically.
        for proc in list((getattr(self.pool, "_processes", None) or {}).values()):
            proc.terminate()


_DASK_TRIM_KEY = "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_"


class _DaskExecutor(FrameExecutor):
    def __init__(self, scheduler: Any = None, n_local: int | None = None, threads: int | None = None) -> None:
        try:
            import dask
            import distributed
        except ImportError:
            raise InputError("Dask is not installed: pip install 'dask[distributed]'") from None
        super().__init__(threads)
        self.cluster = None
        self.own_client = True
        self.warnings: list[str] = []
        if n_local is not None:
            import logging

            self.threads = threads if threads is not None else max(1, (os.cpu_count() or 1) // n_local)
            # Dask's nannies export MALLOC_TRIM_THRESHOLD_=65536 to their workers, which turns
            # off glibc's adaptive mmap threshold: every large temporary is then a fresh
            # mmap, and a reconstruction ran 1.6-2x slower here (README, "Sequences").
            with dask.config.set({_DASK_TRIM_KEY: None}):
                self.cluster = distributed.LocalCluster(
                    # each worker ends with this process (sequence/watchdog.py), also after kill -9
                    preload=["o3d_fluidsurf.sequence.watchdog"],
                    n_workers=n_local,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address=None,
                    silence_logs=logging.ERROR,
                    env={**thread_env(self.threads), PARENT_ENV: str(os.getpid())},
                )
            self.client = distributed.Client(self.cluster)
            self.workers = n_local
            self.description = (
                f"on a Dask local cluster (127.0.0.1) of {n_local} worker processes × {self.threads} torch "
                f"thread{'s' if self.threads > 1 else ''}"
            )
        elif isinstance(scheduler, str):
            self.client = distributed.Client(scheduler, timeout="30s")
            nthreads = self.client.nthreads()
            self.workers = max(1, sum(nthreads.values()))
            self.description = f"on the Dask scheduler {scheduler}: {len(nthreads)} worker{'s' if len(nthreads) != 1 else ''}, {self.workers} task threads"
        elif isinstance(scheduler, distributed.Client):
            self.client = scheduler
            self.own_client = False
            self.workers = max(1, sum(scheduler.nthreads().values()))
            address = getattr(scheduler.scheduler, "address", "?")  # None before the client connects
            self.description = f"on the Dask cluster of {address}: {self.workers} task threads"
        else:
            raise InputTypeError(
                f"scheduler must be an address string or a distributed.Client, got {type(scheduler).__name__}"
            )
        if self.cluster is None:
            trimmed = self.client.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_"))
            if any(v is not None for v in trimmed.values()):
                self.warnings.append(
                    "the Dask workers run with MALLOC_TRIM_THRESHOLD_ set (Dask's default), which slowed "
                    "reconstruction 1.6-2x here; start them with the dask config of the README's "
                    "'Sequences and clusters' section"
                )

    def submit(self, fn: Callable[[FrameTask], FrameResult], task: FrameTask) -> Future:
        key = f"o3d-fluidsurf-frame-{task.frame.label}-{os.urandom(4).hex()}"
        return self.client.submit(fn, self.with_threads(task), key=key, pure=False)

    def close(self, cancel: bool = False) -> None:
        if self.own_client:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def make_executor(
    jobs: int = 1, *, scheduler: Any = None, dask_local: int | None = None, threads: int | None = None
) -> FrameExecutor:
    """The executor for ``jobs`` local processes, a Dask ``scheduler`` or ``dask_local`` Dask workers.

    Parameters
    ----------
    jobs : int ≥ 1, worker processes on this machine (1: frames run in this process).
    scheduler : str (``tcp://host:8786``) or distributed.Client, or None.
    dask_local : int or None, start a Dask LocalCluster of that many single-threaded
        worker processes on 127.0.0.1.
    threads : int or None, torch threads per frame; default ``max(1, cores // workers)``
        locally, ``cores // worker threads`` on each Dask worker.
    """
    check_executor_args(jobs, scheduler, dask_local, threads)
    if scheduler is not None or dask_local is not None:
        return _DaskExecutor(scheduler, dask_local, threads)
    if jobs > 1:
        return _ProcessExecutor(jobs, threads)
    return FrameExecutor(threads)


def check_executor_args(jobs: Any, scheduler: Any, dask_local: Any, threads: Any) -> None:
    """The checks of :func:`make_executor`, without starting anything."""
    _check_count(jobs, "jobs")
    if threads is not None:
        _check_count(threads, "threads")
    if dask_local is not None:
        _check_count(dask_local, "dask_local")
    chosen = [
        name
        for name, on in (
            ("jobs", jobs != 1),
            ("scheduler", scheduler is not None),
            ("dask_local", dask_local is not None),
        )
        if on
    ]
    if len(chosen) > 1:
        raise InputError(f"choose one of jobs, scheduler and dask_local, got {' and '.join(chosen)}")


def _check_count(value: Any, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InputError(f"{name} must be a positive integer, got {value!r}")
