"""Worker processes that end with their parent.

A worker (``--jobs``, a Dask local cluster's workers) whose parent is killed — ``kill -9``
of the command, a farm's job kill — would otherwise live on as an orphan holding its
memory. Each worker watches its parent: Linux's ``PR_SET_PDEATHSIG`` kills it when the
parent dies, and a daemon thread that polls the parent's PID exits the process where
that is missing (or when the parent died before the call). Both are immediate — no
frame is waited for, since a long compiled call could hold a signal handler back for
seconds: the worker's staged outputs stay as named temporaries, which the next run
removes (their names carry the dead PID).

Dask loads this module in each local worker as a preload (``dask_setup``), which also
makes the worker's warnings one line each, as the command line's.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import threading
import time
import warnings
from typing import Any

__all__ = ["PARENT_ENV", "die_with_parent", "dask_setup"]

_PR_SET_PDEATHSIG = 1
#: Seconds between looks at the parent.
POLL_S = 0.25
#: Exit status of a worker that outlived its parent (as if killed by SIGKILL).
ORPHAN_EXIT = 128 + signal.SIGKILL


def _pdeathsig(sig: int) -> bool:
    """Ask Linux for ``sig`` when the parent dies; False where prctl is missing."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return bool(libc.prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0) == 0)
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        return False


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(POLL_S)
    os._exit(ORPHAN_EXIT)


def die_with_parent(parent: int | None = None) -> None:
    """End this process at once when ``parent`` dies.

    ``parent`` is the PID of the process that started this one, as it knew it: a worker
    still importing when its parent is killed is re-parented before it gets here, and
    ``os.getppid()`` (the default) would then name its new parent.
    """
    parent = os.getppid() if parent is None else parent
    _pdeathsig(signal.SIGKILL)
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(ORPHAN_EXIT)
    threading.Thread(target=_watch, args=(parent,), name="o3d_fluidsurf-parent-watch", daemon=True).start()


#: The environment variable through which a Dask local cluster's workers learn the PID
#: of the process that started them (their parent may have died before they ran).
PARENT_ENV = "O3D_FLUIDSURF_PARENT_PID"


def dask_setup(service: Any) -> None:
    """Dask preload hook: a local cluster's worker ends with the process that started it,
    and says its warnings in one line, as the command line does (the voxel-size warnings
    the parent already gave are not repeated)."""
    from o3d_fluidsurf.errors import InputWarning, show_warning_line

    parent = os.environ.get(PARENT_ENV, "")
    die_with_parent(int(parent) if parent.isdigit() else None)
    warnings.simplefilter("ignore", InputWarning)
    warnings.showwarning = show_warning_line
