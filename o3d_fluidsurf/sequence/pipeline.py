"""A sequence in this process as a pipeline: frame i+1 is read while frame i reconstructs
and frame i−1 is written.

Three stages, at most one frame in each (so the memory is bounded by about one frame's
reconstruction, one frame's write and one frame's particles):

- **read** (a helper thread): :func:`~o3d_fluidsurf.sequence.stages.read_stage`;
- **reconstruct** (a helper thread): :func:`~o3d_fluidsurf.sequence.stages.reconstruct_stage`;
- **write** (the calling thread): :func:`~o3d_fluidsurf.sequence.stages.write_stage` —
  meshing, the VDB and the mesh, each through an atomic, verified temporary.

The writes stay in the calling thread on purpose: signals run their Python handlers in
the main thread, so SIGINT/SIGTERM (as :class:`~o3d_fluidsurf.errors.Interrupted`)
unwind the writes' ``with`` blocks and remove the staged files exactly as in the
sequential path. The helper threads hold no staged file, block SIGINT/SIGTERM (the
kernel then hands the signals to the main thread, which wakes from any wait), start no
stage after the run ended, and are daemons: an interrupt does not wait for the frame
being reconstructed (the command line then ends with ``os._exit``; another program's
interpreter waits for that frame at exit, see ``_LIVE``).

The stages overlap safely: torch, numba's ``nogil`` kernels, numpy's I/O, gzip and
OpenVDB's ``write`` release the GIL (OpenVDB's: measured, docs/performance.md); numba's
parallel launches stay serialised under the launch lock of
:mod:`o3d_fluidsurf.kernels.runtime`, which the meshing and smoothing kernels of the
write stage take too; the reconstruct thread's InputWarnings are dropped by a
``showwarning`` that knows the thread (``warnings.catch_warnings`` is process-wide and
not safe across threads).
"""

from __future__ import annotations

import atexit
import concurrent.futures
import contextlib
import queue
import signal
import threading
import time
import warnings
import weakref
from collections.abc import Callable, Generator, Iterable, Iterator
from typing import Any

from o3d_fluidsurf.errors import InputWarning, Interrupted
from o3d_fluidsurf.sequence.frames import FrameResult
from o3d_fluidsurf.sequence.stages import (
    FrameData,
    FrameTask,
    done_result,
    failed_result,
    interrupt_in,
    read_stage,
    reconstruct_stage,
    write_stage,
)

__all__ = ["StageThread", "pipelined_results", "stages_running"]

_SIGNALS = {signal.SIGINT, signal.SIGTERM}

#: Stage threads not yet ended. An interpreter that exits while one still runs torch or
#: numba code aborts in C++'s static destructors ("terminate called without an active
#: exception", seen after SIGTERM mid-frame): :func:`_join_at_exit` waits for them (at
#: most the frame being reconstructed). The command line exits with ``os._exit`` after
#: an interrupt instead, so it does not wait.
_LIVE: weakref.WeakSet[StageThread] = weakref.WeakSet()


def stages_running() -> bool:
    """Whether a stage thread of a pipeline is still alive (e.g. finishing a frame after an interrupt)."""
    return any(stage.thread.is_alive() for stage in list(_LIVE))


@atexit.register
def _join_at_exit() -> None:
    for stage in list(_LIVE):
        stage.stop()
        stage.join()


class StageThread:
    """One pipeline stage: a daemon thread that runs one call at a time, in order.

    ``submit(fn, *args)`` returns a :class:`concurrent.futures.Future`; calls submitted
    after :meth:`stop` are cancelled, never started.
    """

    def __init__(self, name: str) -> None:
        self._calls: queue.SimpleQueue[
            tuple[concurrent.futures.Future[Any], Callable[..., Any], tuple[Any, ...]] | None
        ]
        self._calls = queue.SimpleQueue()
        self._stopped = threading.Event()
        self.thread = threading.Thread(target=self._loop, name=f"o3d_fluidsurf-{name}", daemon=True)
        self.thread.start()
        _LIVE.add(self)

    def _loop(self) -> None:
        with contextlib.suppress(
            AttributeError, OSError, ValueError
        ):  # no pthread_sigmask: the main thread mostly gets them anyway
            signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)
        while True:
            call = self._calls.get()
            if call is None:
                _LIVE.discard(self)
                return
            fut, fn, args = call
            if self._stopped.is_set() or not fut.set_running_or_notify_cancel():
                fut.cancel()
                continue
            try:
                fut.set_result(fn(*args))
            except BaseException as exc:  # handed to the caller, who decides
                fut.set_exception(exc)

    def submit(self, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future[Any]:
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        if self._stopped.is_set():
            fut.cancel()
        else:
            self._calls.put((fut, fn, args))
        return fut

    def stop(self) -> None:
        """Start nothing more; the running call (if any) finishes on its own."""
        self._stopped.set()
        self._calls.put(None)

    def join(self, timeout: float | None = None) -> None:
        self.thread.join(timeout)


@contextlib.contextmanager
def _quiet_input_warnings(thread: threading.Thread) -> Iterator[None]:
    """Drop InputWarnings shown from ``thread`` (the sequence warned once, on its first
    frame); other threads' warnings are shown as before."""
    shown = warnings.showwarning

    def show(message: Any, category: type[Warning], *args: Any, **kwargs: Any) -> None:
        if threading.current_thread() is thread and issubclass(category, InputWarning):
            return
        shown(message, category, *args, **kwargs)

    warnings.showwarning = show
    try:
        yield
    finally:
        if warnings.showwarning is show:  # unless someone replaced it meanwhile
            warnings.showwarning = shown


def _outcome(fut: concurrent.futures.Future[Any]) -> tuple[Any, BaseException | None]:
    """A stage's value and None, or None and the exception it raised (an interrupt while
    waiting propagates)."""
    try:
        return fut.result(), None
    except concurrent.futures.CancelledError as exc:
        return None, exc
    except Exception as exc:
        return None, exc


def _timed(fn: Callable[..., Any]) -> Callable[..., tuple[Any, float]]:
    def run(*args: Any) -> tuple[Any, float]:
        t0 = time.perf_counter()
        return fn(*args), time.perf_counter() - t0

    return run


class _Reconstructing:
    """A frame in the reconstruct stage: its task, its data (or the read's error), the future."""

    def __init__(self, task: FrameTask, data: FrameData | None, error: BaseException | None, fut: Any) -> None:
        self.task, self.data, self.error, self.fut = task, data, error, fut


def _write(frame: _Reconstructing) -> FrameResult:
    """Wait for ``frame``'s reconstruction, write it here; its result (failures included)."""
    task, data = frame.task, frame.data
    if data is None:
        return failed_result(task, frame.error or RuntimeError("not read"), None, 0.0)
    got, error = _outcome(frame.fut)
    if error is not None:
        return failed_result(task, error, data.count, data.seconds)
    surface, compute_s = got
    t0 = time.perf_counter()
    try:
        written = write_stage(task, data, surface)
    except Exception as exc:
        signalled = interrupt_in(exc)  # a signal inside an import or a compiled call
        if signalled is not None:
            raise Interrupted(signalled.signum) from exc
        return failed_result(task, exc, data.count, data.seconds + compute_s + time.perf_counter() - t0)
    return done_result(task, data, surface, written, data.seconds + compute_s + time.perf_counter() - t0)


def pipelined_results(
    tasks: Iterable[FrameTask], threads_of: Callable[[FrameTask], int | None]
) -> Generator[FrameResult, None, None]:
    """Each task's result, in order, with read, reconstruct and write overlapped.

    Parameters
    ----------
    tasks : FrameTask, in frame order (with their voxel size set).
    threads_of : the torch threads of a task's reconstruction.

    Returns
    -------
    results : iterator of FrameResult; ``seconds`` of a frame is the sum of its three
        stages' times (they overlap other frames'). Closing the iterator early starts
        no further stage; a reconstruction already running finishes in its thread,
        unused.
    """
    reader, computer = StageThread("read"), StageThread("reconstruct")
    try:
        with _quiet_input_warnings(computer.thread):
            yield from _stages(iter(tasks), reader, computer, threads_of)
    finally:
        # On an early close or an interrupt the frame being reconstructed (if any) is
        # not waited for: its thread finishes it, drops it and ends; it holds no file.
        reader.stop()
        computer.stop()


def _stages(
    tasks: Iterator[FrameTask],
    reader: StageThread,
    computer: StageThread,
    threads_of: Callable[[FrameTask], int | None],
) -> Generator[FrameResult, None, None]:
    """The pipeline's schedule: at step i, wait for frame i−1's reconstruction and frame
    i's read, start frame i+1's read and frame i's reconstruction, then write frame i−1."""
    reconstruct = _timed(lambda task, data: reconstruct_stage(task, data, threads_of(task), quiet=False))
    task = next(tasks, None)
    reading = None if task is None else reader.submit(read_stage, task)
    previous: _Reconstructing | None = None
    while task is not None:
        if previous is not None and previous.fut is not None:
            concurrent.futures.wait([previous.fut])  # the reconstruct stage is free again
        data, error = _outcome(reading) if reading is not None else (None, None)
        following = next(tasks, None)
        reading = None if following is None else reader.submit(read_stage, following)
        fut = computer.submit(reconstruct, task, data) if data is not None else None
        current = _Reconstructing(task, data, error, fut)
        if previous is not None:
            yield _write(previous)
        previous, task = current, following
    if previous is not None:
        yield _write(previous)
