"""What keeps the command line from losing data silently: signals as exceptions (so staged
outputs are removed), one-line warnings, checks of the output folders before the work,
and messages in the command line's words (standard library only: ``--help`` stays cheap)."""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import signal
import sys
import threading
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import FrameType

from o3d_fluidsurf.errors import PROG, show_warning_line

__all__ = [
    "BYTES_PER_PARTICLE",
    "check_output_folders",
    "cli_words",
    "exit_now",
    "interrupts_as_exceptions",
    "is_io_error",
    "one_line_warnings",
    "warn_free_space",
]

#: Output bytes per particle, measured on a 24 K-particle SPlisHSPlasH frame (1.77 MB
#: VDB, 2.49 MB binary PLY with normals): for the free-space warning.
BYTES_PER_PARTICLE = {"vdb": 73, "mesh": 102}

_NO_SPACE = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO}
_READ_ONLY = {errno.EACCES, errno.EPERM, errno.EROFS}


#: Set (to anything but "" or "0") to end the console script through the interpreter's
#: normal shutdown instead of :func:`exit_now` (e.g. for coverage tools, which write at exit).
SLOW_EXIT_ENV = "O3D_FLUIDSURF_SLOW_EXIT"


def exit_now(status: int, *, force: bool = False) -> None:
    """End the process with ``status`` without the interpreter's finalisation, where that is safe.

    Tearing down the imported modules costs about 1.3 s after ``import torch`` alone (and
    ~2 s after a reconstruction, measured: ``docs/performance.md``, "Start-up"), for
    nothing: the outputs are synced and renamed by then. So once the command is done,
    stdout and stderr are flushed and the process ends with :func:`os._exit`, unless
    something could still need the normal shutdown: another live non-daemon thread (the
    interpreter would join it; daemon threads, such as tqdm's monitor, it would not), a
    child process of :mod:`multiprocessing` (a sequence's workers), or
    :data:`SLOW_EXIT_ENV` set. Then (and if a stream cannot be flushed) it raises
    :class:`SystemExit` as before. ``force``: end at once whatever runs beside (after
    SIGINT/SIGTERM, the staged files already removed: nothing should be waited for).
    """
    slow = os.environ.get(SLOW_EXIT_ENV, "") not in ("", "0")
    mp = sys.modules.get("multiprocessing")
    children = bool(mp.active_children()) if mp is not None else False
    me = threading.current_thread()
    joined = [t for t in threading.enumerate() if t is not me and not t.daemon and t.is_alive()]
    if not force and (slow or children or joined):
        raise SystemExit(status)
    try:
        for stream in (sys.stdout, sys.stderr):
            if stream is not None:
                stream.flush()
    except (OSError, ValueError):  # a closed or broken stream: let the interpreter report it
        if not force:
            raise SystemExit(status) from None
    os._exit(status)


@contextlib.contextmanager
def interrupts_as_exceptions(exiting: bool = False) -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`~o3d_fluidsurf.errors.Interrupted` in the main
    thread, so the ``with`` blocks of the staged outputs remove them on the way out. A
    second signal while the first unwinds is ignored (the clean-up finishes).

    ``exiting``: the process ends after the block (the console script), so both signals
    are ignored afterwards instead of restored: one arriving while the interpreter shuts
    down must not turn a finished run into a killed one.
    """
    from o3d_fluidsurf.errors import Interrupted

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired = [False]

    def handler(signum: int, _frame: FrameType | None) -> None:
        if fired[0]:
            return
        fired[0] = True
        raise Interrupted(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, signal.SIG_IGN if exiting else h)


@contextlib.contextmanager
def one_line_warnings() -> Iterator[None]:
    """Every Python warning is one ``o3d-fluidsurf: warning: ...`` line on stderr (no
    source line, no file name); numpy's floating-point warnings are off (the checks
    before the work refuse what would overflow)."""

    with warnings.catch_warnings():
        warnings.showwarning = show_warning_line
        warnings.simplefilter("default")
        warnings.filterwarnings("ignore", category=RuntimeWarning, module="numpy")
        yield


#: Library words → the command line's options, in error messages.
_CLI_WORDS = (
    (", or ReconstructionParams(particle_aabb=...))", ")"),
    ("voxel_size=", "--voxel-size "),
    ("pass voxel_size explicitly", "give --voxel-size"),
    ("suggest_voxel_size needs", "suggesting a voxel size needs"),
    ("voxel_size", "--voxel-size"),
    ("ReconstructionParams.memory_budget_bytes", "the memory budget"),
    ("ReconstructionParams(particle_aabb=...)", "--particle-aabb-min/--particle-aabb-max"),
)


def cli_words(message: str) -> str:
    """A library message with its argument names replaced by the command line's options."""
    for lib, cli in _CLI_WORDS:
        message = message.replace(lib, cli)
    return message


def is_io_error(exc: BaseException) -> bool:
    """Whether ``exc`` is an output failure (exit status 4), not bad input."""
    from o3d_fluidsurf.errors import OutputError

    if isinstance(exc, OutputError):
        return True
    return isinstance(exc, OSError) and exc.errno in (_NO_SPACE | _READ_ONLY) and not isinstance(exc, FileNotFoundError)


def check_output_folders(outputs: Sequence[Path]) -> None:
    """Before any work: every output's folder exists (else InputError, exit 2) and is
    writable (else OutputError, exit 4); each message names the output."""
    from o3d_fluidsurf.errors import InputError, OutputError

    for out in outputs:
        folder = out.parent if str(out.parent) else Path(".")
        if not folder.is_dir():
            raise InputError(f"output directory {folder} does not exist (for {out})")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise OutputError(f"cannot write {out}: the folder {folder} is not writable", errno.EACCES)


def warn_free_space(outputs: Sequence[Path], n_particles: int, frames: int = 1) -> None:
    """One warning line per file system whose free space is below the outputs' expected
    size (:data:`BYTES_PER_PARTICLE`, times ``frames``); the write itself still decides."""
    need: dict[Path, int] = {}
    for out in outputs:
        kind = "vdb" if out.suffix.lower() == ".vdb" else "mesh"
        folder = out.parent if str(out.parent) else Path(".")
        need[folder] = need.get(folder, 0) + BYTES_PER_PARTICLE[kind] * n_particles * frames
    for folder, n in need.items():
        try:
            free = shutil.disk_usage(folder).free
        except OSError:
            continue
        if free < n:
            sys.stderr.write(
                f"{PROG}: warning: {folder} has {free / 1e6:.1f} MB free; the outputs need about {n / 1e6:.1f} MB\n"
            )
