"""Exceptions, one class per pipeline stage, and the one-line form of messages and warnings.

All derive from :class:`FluidSurfError` and from ``ValueError`` (or ``TypeError`` for
wrong types), so callers can catch either the specific stage or the builtin.
"""

from __future__ import annotations

import sys
from typing import Any


class FluidSurfError(Exception):
    """Base class of every error raised on purpose by o3d_fluidsurf."""


class InputError(FluidSurfError, ValueError):
    """Particle positions or arguments have the wrong shape, values or range."""


class InputTypeError(FluidSurfError, TypeError):
    """An argument has a type we cannot interpret."""


class MemoryBudgetError(FluidSurfError, ValueError):
    """The grid the reconstruction would need exceeds the memory budget."""


class ModelError(FluidSurfError, ValueError):
    """A model file is missing, corrupt, foreign or has inconsistent widths."""


class VDBError(FluidSurfError, RuntimeError):
    """OpenVDB bindings are missing or a VDB file cannot be read or written."""


class MeshError(FluidSurfError, RuntimeError):
    """Meshing failed (for example the iso value lies outside the band)."""


class ParticleFileError(FluidSurfError, ValueError):
    """A particle file cannot be read (unknown format, corrupt or empty)."""


class OutputError(FluidSurfError, OSError):
    """An output could not be written completely: no space, a quota, an I/O error, a
    folder that is not writable, or a written file that its check refused. Nothing
    was published (the command line exits 4)."""

    def __init__(self, message: str, code: int | None = None) -> None:
        super().__init__(message)
        self.errno = code  # type: ignore[misc]  # OSError's attribute, set after the one-argument init


class OutputBusyError(FluidSurfError, RuntimeError):
    """Another live process holds the lock of an output folder (the command line exits 5)."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived: raised in the main thread, so every staged output is
    removed on the way out (the command line exits 128 + the signal number)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


class InputWarning(UserWarning):
    """An argument is valid but cannot give a useful result (e.g. a voxel size as large as the fluid).
    The command line turns it into an error."""


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message ('' for an empty one), for one-line errors."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


#: The program's name in one-line messages.
PROG = "o3d-fluidsurf"


def printable(text: str) -> str:
    """``text`` with control and other non-printable characters escaped (``\\x00``, ``\\u200b``)."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in text)


def show_warning_line(
    message: Any, category: type, filename: str, lineno: int, file: Any = None, line: Any = None
) -> None:
    """A ``warnings.showwarning`` that writes one ``o3d-fluidsurf: warning: ...`` line on
    stderr (no source line, no file name, non-printable characters escaped): the command
    line's, its worker processes' and its Dask workers' warnings read alike."""
    sys.stderr.write(f"{PROG}: warning: {printable(' '.join(str(message).split()))}\n")
