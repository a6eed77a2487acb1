"""Exceptions, one class per pipeline stage.

All derive from :class:`FluidSurfError` and from ``ValueError`` (or ``TypeError`` for
wrong types), so callers can catch either the specific stage or the builtin.
"""

from __future__ import annotations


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


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message ('' for an empty one), for one-line errors."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""
