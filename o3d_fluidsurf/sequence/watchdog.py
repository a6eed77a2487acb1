"""Worker processes that end with their parent.

A worker (``--jobs``, a Dask local cluster's workers) whose parent is killed — ``kill -9``
of the command, a farm's job kill — would otherwise live on as an orphan holding its
memory. Each worker watches its parent: Linux's ``PR_SET_PDEATHSIG`` sends it SIGTERM
when the parent dies, and a daemon thread that polls the parent's PID does the same
where that is missing (or when the parent died before the call). SIGTERM ends a frame
through its exception path, so the worker's staged outputs are removed; a worker that
is still there a few seconds later exits hard.

Dask loads this module in each local worker as a preload (``dask_setup``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import threading
import time
from typing import Any

__all__ = ["die_with_parent", "dask_setup"]

_PR_SET_PDEATHSIG = 1
#: Seconds between looks at the parent, and the grace before a hard exit.
POLL_S = 0.5
GRACE_S = 5.0


def _pdeathsig(sig: int) -> bool:
    """Ask Linux for ``sig`` when the parent dies; False where prctl is missing."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0) == 0
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        return False


def _end(sig: int) -> None:
    os.kill(os.getpid(), sig)  # the handler (or the default action) ends the process
    time.sleep(GRACE_S)
    os._exit(128 + sig)


def _watch(parent: int, sig: int) -> None:
    while os.getppid() == parent:
        time.sleep(POLL_S)
    _end(sig)


def die_with_parent(parent: int | None = None, sig: int = signal.SIGTERM) -> None:
    """End this process with ``sig`` when ``parent`` (default: the current parent) dies."""
    parent = os.getppid() if parent is None else parent
    _pdeathsig(sig)
    if os.getppid() != parent:  # the parent died before prctl took effect
        _end(sig)
    threading.Thread(target=_watch, args=(parent, sig), name="o3d_fluidsurf-parent-watch", daemon=True).start()


def dask_setup(service: Any) -> None:
    """Dask preload hook: a local cluster's worker ends with the process that started it."""
    die_with_parent()
