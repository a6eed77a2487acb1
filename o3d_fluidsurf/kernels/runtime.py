"""The numba runtime: import, threading layer, launch lock, thread counts, the block-key layout."""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import threading
import types
from collections.abc import Callable, Iterator
from typing import Any

# numba's workqueue threads sleep between kernels. Its OpenMP threads spin after each
# parallel loop and made torch's float32 convolutions 3.5× slower here (measured); the
# Debian TBB is too old for numba (a warning). workqueue does not allow concurrent
# launches from several threads, so launches are serialised by `_LAUNCH` below.
# When numba is already imported, the environment is left alone and only its config is
# set: numba reloads its whole config from the environment at the next compile when a
# NUMBA_* variable has changed, which would undo settings made in code (the SLP switch
# below, a thread count).
THREADING_LAYER = os.environ.get("NUMBA_THREADING_LAYER", "workqueue")
if "numba" not in sys.modules:
    os.environ.setdefault("NUMBA_THREADING_LAYER", THREADING_LAYER)


numba: Any
njit: Any
prange: Any
try:
    import numba

    HAVE_NUMBA = True
    numba.config.THREADING_LAYER = THREADING_LAYER  # if numba was imported before us
    njit, prange = numba.njit, numba.prange
except ImportError:  # pragma: no cover - numba is a dependency; without it every stage runs its reference
    numba = None
    HAVE_NUMBA = False

    def njit(*args: Any, **kwargs: Any) -> Any:
        """Stand-in for ``numba.njit``: the kernels stay plain (never called: :func:`use_compiled` is False)."""
        if len(args) == 1 and callable(args[0]) and not kwargs:
            return args[0]
        return lambda func: func

    prange = range

#: The one switch between each stage's compiled kernels and its numpy reference:
#: ``O3D_FLUIDSURF_KERNELS=reference`` in the environment, or :func:`reference_kernels`.
KERNELS_ENV = "O3D_FLUIDSURF_KERNELS"
_reference = [os.environ.get(KERNELS_ENV, "compiled").strip().lower() == "reference"]


def use_compiled() -> bool:
    """Whether the stages run their compiled kernels (True) or their numpy references."""
    return HAVE_NUMBA and not _reference[0]


@contextlib.contextmanager
def reference_kernels(reference: bool = True) -> Iterator[None]:
    """Run every stage on its numpy reference inside the block (process-wide, for tests and checks)."""
    before = _reference[0]
    _reference[0] = bool(reference)
    try:
        yield
    finally:
        _reference[0] = before


#: Variables that cap the OpenMP, BLAS and numba thread pools of a process.
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


def thread_env(threads: int) -> dict[str, str]:
    """The environment variables that cap a new process's thread pools at ``threads``
    (Open3D and pymeshlab use OpenMP)."""
    return {v: str(int(threads)) for v in THREAD_VARS}


_LAUNCH = threading.Lock()


def serialised(kernel: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(kernel)
    def launch(*args: Any) -> Any:
        with _LAUNCH:
            return kernel(*args)

    return launch


def serial_twin(func: Callable[..., Any]) -> Callable[..., Any]:
    """A copy of ``func`` under its own name, to compile without ``parallel``.

    numba's on-disk cache is keyed by the function's name, not by its ``parallel``
    flag: compiled from the same function, a serial twin could load the parallel
    build from the cache and launch threads from the network's workers (the
    workqueue layer then aborts the process).
    """
    twin = types.FunctionType(
        func.__code__, func.__globals__, func.__name__ + "_serial", func.__defaults__, func.__closure__
    )
    twin.__qualname__ = func.__qualname__ + "_serial"
    twin.__doc__ = func.__doc__
    return twin


_SLP_LOCK = threading.Lock()


def with_slp(kernel: Callable[..., Any]) -> Callable[..., Any]:
    """Compile ``kernel`` (lazily, on its first call) with LLVM's SLP vectoriser on.

    numba leaves it off by default; the fine splat's unrolled 16-wide rows only
    vectorise with it (4.5× on the row loop, measured). The setting is read when a
    function is compiled, so it is switched on around the first call (under a lock:
    the network's workers call some of these kernels concurrently) and restored. If a
    NUMBA_* environment variable changed since numba last read them, its compiler
    reloads the config and the build is made without SLP: slower, the same values.
    """

    @functools.wraps(kernel, assigned=("__name__", "__qualname__", "__doc__", "__module__"), updated=())
    def launch(*args: Any) -> Any:
        if kernel.signatures:  # type: ignore[attr-defined]  # compiled, or loaded from numba's cache, already
            return kernel(*args)
        with _SLP_LOCK:
            before = numba.config.SLP_VECTORIZE
            numba.config.SLP_VECTORIZE = 1
            try:
                return kernel(*args)
            finally:
                numba.config.SLP_VECTORIZE = before

    launch.dispatcher = kernel  # type: ignore[attr-defined]
    return launch


def thread_count() -> int:
    """Threads the compiled kernels use when launched from the calling thread."""
    return numba.get_num_threads() if HAVE_NUMBA else 1


def set_thread_count(threads: int) -> None:
    """Set :func:`thread_count` for the calling thread (numba's setting is per thread)."""
    if HAVE_NUMBA:
        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))


@contextlib.contextmanager
def kernel_threads(threads: int | None) -> Iterator[None]:
    """Run the compiled kernels on ``threads`` threads inside the block (None: leave as is)."""
    if not HAVE_NUMBA or threads is None:
        yield
        return
    before = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(before)
