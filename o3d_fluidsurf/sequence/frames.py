"""Frames of a sequence: file-name patterns, frame numbers, per-frame results."""

from __future__ import annotations

import dataclasses
import glob
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from o3d_fluidsurf.errors import FluidSurfError, InputError, InputTypeError

if TYPE_CHECKING:  # pragma: no cover
    from o3d_fluidsurf.surface import FluidSurface


#: The frame-number placeholder in file patterns (splashsurf's).
PLACEHOLDER = "{}"


Status = Literal["done", "skipped", "failed"]


# --------------------------------------------------------------------------- frames
@dataclasses.dataclass(frozen=True)
class Frame:
    """One frame of a sequence.

    Attributes
    ----------
    index : int, position in the sequence (0-based).
    number : int, the frame number (parsed from the file name; ``index`` for data
        given without a name).
    label : str, the frame number as written in the file name (zero padding kept);
        what replaces ``{}`` in output patterns.
    source : Path, or (N, 3) float64 positions.
    """

    index: int
    number: int
    label: str
    source: Any

    def describe(self) -> str:
        """The source as a short text (its path, or ``<array of N particles>``)."""
        if isinstance(self.source, Path):
            return str(self.source)
        return f"<array of {len(self.source):,} particles>"


def split_pattern(pattern: str | os.PathLike[str], what: str) -> tuple[str, str]:
    if not isinstance(pattern, (str, os.PathLike)):
        raise InputTypeError(f"{what} must be a str or os.PathLike, got {type(pattern).__name__}")
    text = os.fspath(pattern)
    count = text.count(PLACEHOLDER)
    if count != 1:
        raise InputError(
            f"{what} {text!r} must contain the frame-number placeholder {PLACEHOLDER} exactly once, found {count}"
        )
    head, tail = text.split(PLACEHOLDER)
    return head, tail


def expand_pattern(pattern: str | os.PathLike[str], start: int | None = None, end: int | None = None) -> list[Frame]:
    """The files matching a frame pattern, in numeric frame order.

    Parameters
    ----------
    pattern : path with one ``{}`` in its file name, e.g. ``frames/fluid_{}.bgeo``;
        ``{}`` matches one or more decimal digits.
    start, end : int or None, keep only frame numbers ``start ≤ n ≤ end``.

    Returns
    -------
    frames : list of Frame, sorted by frame number (``fluid_2`` before ``fluid_10``),
        ``index`` counting from 0 within the selection.

    Raises
    ------
    InputError
        No or several ``{}``, ``{}`` in a directory name, no matching file, or two files
        with the same frame number (``fluid_7`` and ``fluid_007``).
    """
    head, tail = split_pattern(pattern, "input pattern")
    if os.sep in tail or (os.altsep and os.altsep in tail):
        raise InputError(
            f"input pattern {os.fspath(pattern)!r}: {PLACEHOLDER} must be in the file name, not a directory"
        )
    for name, value in (("start", start), ("end", end)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer))):
            raise InputTypeError(f"{name} must be an int or None, got {type(value).__name__}")
    if start is not None and end is not None and start > end:
        raise InputError(f"start frame {start} is after end frame {end}")
    directory, prefix = os.path.split(head)
    regex = re.compile(re.escape(prefix) + r"([0-9]+)" + re.escape(tail))
    found: dict[int, tuple[str, Path]] = {}
    for path in glob.glob(glob.escape(head) + "*" + glob.escape(tail)):
        m = regex.fullmatch(os.path.basename(path))
        if m is None or not os.path.isfile(path):
            continue
        label = m.group(1)
        number = int(label)
        if number in found:
            other = found[number][1]
            raise InputError(f"frame {number} matches two files: {other} and {path}")
        found[number] = (label, Path(path))
    if not found:
        raise InputError(f"no file matches {os.fspath(pattern)!r} (in {directory or '.'})")
    numbers = sorted(n for n in found if (start is None or n >= start) and (end is None or n <= end))
    if not numbers:
        raise InputError(
            f"no frame of {os.fspath(pattern)!r} lies in {start if start is not None else '…'}–"
            f"{end if end is not None else '…'} (frames {min(found)}–{max(found)} exist)"
        )
    return [Frame(i, n, found[n][0], found[n][1]) for i, n in enumerate(numbers)]


def output_path(pattern: str | os.PathLike[str], frame: Frame | str) -> Path:
    """``pattern`` with ``{}`` replaced by the frame's label (its number as written)."""
    head, tail = split_pattern(pattern, "output pattern")
    label = frame.label if isinstance(frame, Frame) else str(frame)
    return Path(head + label + tail)


def as_frames(frames: Any) -> list[Frame]:
    """Normalise the ``frames`` argument of :func:`reconstruct_sequence`."""
    from o3d_fluidsurf.structures.particles import as_positions

    if isinstance(frames, (str, os.PathLike)):
        if PLACEHOLDER in os.fspath(frames):
            return expand_pattern(frames)
        raise InputTypeError(
            f"frames must be an iterable of frames or a pattern with {PLACEHOLDER}, got the single path {os.fspath(frames)!r}"
        )
    if isinstance(frames, np.ndarray) and frames.ndim == 2:
        raise InputTypeError("frames must be an iterable of frames; got one (N, 3) array (wrap it in a list)")
    try:
        items = list(frames)
    except TypeError:
        raise InputTypeError(f"frames must be an iterable, got {type(frames).__name__}") from None
    out: list[Frame] = []
    for i, item in enumerate(items):
        if isinstance(item, Frame):
            out.append(dataclasses.replace(item, index=i))
        elif isinstance(item, (str, os.PathLike)):
            out.append(Frame(i, i, str(i), Path(item)))
        else:
            # converted here: Open3D clouds do not travel to worker processes
            out.append(Frame(i, i, str(i), as_positions(item, name=f"frames[{i}]")))
    if not out:
        raise InputError("frames is empty")
    return out


@dataclasses.dataclass(frozen=True)
class SequenceStart:
    """What a sequence run decided before its first frame: reported to ``on_start``.

    Attributes
    ----------
    frames : tuple of Frame, the whole sequence.
    todo : int, frames to reconstruct (the others have complete outputs, or none to do).
    removed_temps : tuple of Path, stale temporary files of earlier, killed runs deleted.
    voxel_size : float or None, the Δx of every frame (None when nothing is to do).
    voxel_size_from : Frame or None, the frame Δx was suggested from (None: it was given).
    executor : str or None, where the frames run (None when nothing is to do).
    warnings : tuple of str, the executor's notes (e.g. threads clamped).
    """

    frames: tuple[Frame, ...]
    todo: int
    removed_temps: tuple[Path, ...] = ()
    voxel_size: float | None = None
    voxel_size_from: Frame | None = None
    executor: str | None = None
    warnings: tuple[str, ...] = ()


# ------------------------------------------------------------------ per-frame function
@dataclasses.dataclass(frozen=True)
class FrameResult:
    """What became of one frame.

    Attributes
    ----------
    index, number, label : as in :class:`Frame`.
    source : str, the input path or a short description of the array.
    status : ``"done"`` (reconstructed), ``"skipped"`` (complete outputs existed) or
        ``"failed"`` (see ``error``).
    surface : FluidSurface or None, kept only when asked for (``keep_surfaces``).
    error : Exception or None, why the frame failed.
    particles : int or None, particles reconstructed (after the particle domain's
        cut; None when skipped or unreadable).
    voxel_size : float or None, the Δx used.
    seconds : float, wall time of the frame in its worker (read, reconstruct, write).
    outputs : tuple of Path, files written (or found complete, when skipped).
    particles_dropped : int, particles outside the particle domain
        (``ReconstructionParams.particle_aabb``), not reconstructed.
    mesh : dict or None, what the mesh options did (``FluidSurface.stats["mesh"]``:
        triangle counts, the smoothing's volume change, the ``check``), when given.
    """

    index: int
    number: int
    label: str
    source: str
    status: Status
    surface: FluidSurface | None = None
    error: BaseException | None = None
    particles: int | None = None
    voxel_size: float | None = None
    seconds: float = 0.0
    outputs: tuple[Path, ...] = ()
    particles_dropped: int = 0
    mesh: dict[str, Any] | None = None

    @property
    def ok(self) -> bool:
        """True unless the frame failed."""
        return self.status != "failed"

    @property
    def message(self) -> str:
        """The error as one line naming the source (empty when ``ok``)."""
        if self.error is None:
            return ""
        exc = self.error
        if isinstance(exc, OSError) and exc.strerror:
            text = f"{exc.filename}: {exc.strerror}" if exc.filename is not None else exc.strerror
        else:
            text = str(exc) or type(exc).__name__
        if not isinstance(exc, (FluidSurfError, OSError)):
            text = f"{type(exc).__name__}: {text}"
        text = " ".join(text.split())
        # readers name the file already (absolute, as the worker saw it)
        named = text.startswith(self.source) or (
            isinstance(exc, (FluidSurfError, OSError)) and os.path.basename(self.source) in text
        )
        return text if named else f"{self.source}: {text}"
