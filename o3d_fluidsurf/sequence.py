"""Frame sequences: many frames, one voxel size, resumable outputs, local or Dask workers.

The pieces, used by both :func:`reconstruct_sequence` and ``o3d-fluidsurf sequence``:

* :func:`expand_pattern` — ``frames/fluid_{}.bgeo`` → the matching files as
  :class:`Frame` objects in numeric frame order (``{}`` is the frame number as written
  in the file name, zero padding kept, as in splashsurf).
* :func:`output_path` — ``out/surface_{}.vdb`` with a frame's number substituted.
* :func:`check_vdb_file`, :func:`check_mesh_file` — cheap structural checks deciding
  whether an existing output is complete, so reruns skip finished frames.
* one per-frame function (``_process_frame``: read, reconstruct, write atomically)
  run by one executor abstraction (:class:`FrameExecutor`) with three back ends: in
  this process, a spawn-context ``ProcessPoolExecutor`` (``jobs``), or Dask
  distributed (``scheduler`` address or ``dask_local`` workers on loopback).

Results come back in frame order whatever order the workers finish in.
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import hashlib
import io as _io
import os
import pickle
import re
import struct
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

from ._types import Device
from .errors import FluidSurfError, InputError, InputTypeError
from .params import ReconstructionParams

if TYPE_CHECKING:  # pragma: no cover
    from .network import FluidSDFNet
    from .surface import FluidSurface

__all__ = [
    "Frame",
    "FrameExecutor",
    "FrameResult",
    "check_mesh_file",
    "check_vdb_file",
    "expand_pattern",
    "make_executor",
    "output_path",
    "reconstruct_sequence",
    "stale_temp_files",
]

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


def _split_pattern(pattern: str | os.PathLike[str], what: str) -> tuple[str, str]:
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
    head, tail = _split_pattern(pattern, "input pattern")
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
    head, tail = _split_pattern(pattern, "output pattern")
    label = frame.label if isinstance(frame, Frame) else str(frame)
    return Path(head + label + tail)


def _as_frames(frames: Any) -> list[Frame]:
    """Normalise the ``frames`` argument of :func:`reconstruct_sequence`."""
    from .particles import as_positions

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


# --------------------------------------------------------------------- output checks
_VDB_MAGIC = 0x56444220  # "VDB " as the little-endian int64 OpenVDB files start with
# File format versions (openvdb/version.h): grid instancing adds a descriptor field at
# 216; per-grid compression flags precede the grid metadata from 222 on.
_VDB_FILE_VERSION_INSTANCING = 216
_VDB_FILE_VERSION_NODE_MASK_COMPRESSION = 222


class _Reader:
    """Bounds-checked little-endian reads from a file, for the header walk."""

    def __init__(self, fh: Any, size: int) -> None:
        self.fh = fh
        self.size = size

    def read(self, n: int) -> bytes:
        if n < 0 or self.fh.tell() + n > self.size:
            raise ValueError(f"truncated at byte {self.fh.tell():,} (needs {n:,} more bytes, file has {self.size:,})")
        return self.fh.read(n)

    def unpack(self, fmt: str) -> tuple[Any, ...]:
        return struct.unpack(fmt, self.read(struct.calcsize(fmt)))

    def string(self) -> bytes:
        (n,) = self.unpack("<I")
        if n > 1 << 20:
            raise ValueError(f"implausible string length {n:,} at byte {self.fh.tell() - 4:,}")
        return self.read(n)

    def metamap(self) -> dict[str, tuple[str, bytes]]:
        (count,) = self.unpack("<i")
        if not 0 <= count < 1 << 16:
            raise ValueError(f"implausible metadata count {count}")
        out = {}
        for _ in range(count):
            name = self.string().decode("utf-8", errors="replace")
            kind = self.string().decode("utf-8", errors="replace")
            (n,) = self.unpack("<i")
            if n < 0:
                raise ValueError(f"negative metadata size for {name!r}")
            out[name] = (kind, self.read(n))
        return out


def check_vdb_file(path: str | os.PathLike[str]) -> str | None:
    """Whether ``path`` is a complete OpenVDB file, from its header and grid table.

    Walks the file header, the file metadata and every grid descriptor: OpenVDB writes
    each grid's start, data and end offsets after the grid itself, and the next
    descriptor starts at the previous grid's end, so a file cut short anywhere, or one
    whose grids were never finished, fails the walk. Reads a few hundred bytes, not the
    voxels (:func:`o3d_fluidsurf.vdb.read_vdb` is the full check; the tests compare them).

    Returns
    -------
    reason : None if the file is complete, else why not (one line).
    """
    p = Path(path)
    try:
        size = p.stat().st_size
        with open(p, "rb") as fh:
            r = _Reader(fh, size)
            (magic,) = r.unpack("<q")
            if magic != _VDB_MAGIC:
                return "not an OpenVDB file (no 'VDB' magic number)"
            version, _major, _minor = r.unpack("<III")
            (has_offsets,) = r.unpack("<B")
            if not has_offsets:
                return "no grid offsets (a stream, not a file): cannot be checked cheaply"
            r.read(36)  # UUID
            r.metamap()
            (n_grids,) = r.unpack("<i")
            if n_grids < 1:
                return f"holds {n_grids} grids"
            for g in range(n_grids):
                name = r.string().decode("utf-8", errors="replace")
                r.string()  # grid type
                if version >= _VDB_FILE_VERSION_INSTANCING:
                    r.string()  # instance parent
                grid_pos, block_pos, end_pos = r.unpack("<qqq")
                here = fh.tell()
                if not here <= grid_pos <= block_pos <= end_pos:
                    return f"grid {g} ({name!r}) has inconsistent offsets {grid_pos}, {block_pos}, {end_pos}"
                if end_pos > size:
                    return f"truncated: grid {name!r} ends at byte {end_pos:,}, the file has {size:,}"
                fh.seek(grid_pos)
                if version >= _VDB_FILE_VERSION_NODE_MASK_COMPRESSION:
                    r.unpack("<I")  # compression flags
                r.metamap()
                fh.seek(end_pos)
    except OSError as exc:
        return f"cannot read ({exc.strerror or exc})"
    except ValueError as exc:
        return str(exc)
    return None


def vdb_feature_voxel_size(path: str | os.PathLike[str]) -> float | None:
    """The ``feature_voxel_size`` (Δx) metadata of the first grid of an o3d_fluidsurf VDB, or None."""
    from .vdb import META_FEATURE_VOXEL_SIZE

    try:
        with open(path, "rb") as fh:
            r = _Reader(fh, os.fstat(fh.fileno()).st_size)
            r.unpack("<q")
            version, _major, _minor = r.unpack("<III")
            r.unpack("<B")
            r.read(36)
            r.metamap()
            r.unpack("<i")
            r.string()
            r.string()
            if version >= _VDB_FILE_VERSION_INSTANCING:
                r.string()
            grid_pos, _block, _end = r.unpack("<qqq")
            fh.seek(grid_pos)
            if version >= _VDB_FILE_VERSION_NODE_MASK_COMPRESSION:
                r.unpack("<I")
            meta = r.metamap()
    except (OSError, ValueError, struct.error):
        return None
    kind, data = meta.get(META_FEATURE_VOXEL_SIZE, ("", b""))
    if kind == "double" and len(data) == 8:
        return float(struct.unpack("<d", data)[0])
    if kind == "float" and len(data) == 4:
        return float(struct.unpack("<f", data)[0])
    return None


_PLY_TYPES = {
    "char": 1,
    "int8": 1,
    "uchar": 1,
    "uint8": 1,
    "short": 2,
    "int16": 2,
    "ushort": 2,
    "uint16": 2,
    "int": 4,
    "int32": 4,
    "uint": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


def check_mesh_file(path: str | os.PathLike[str]) -> str | None:
    """Whether ``path`` is a complete, non-empty triangle mesh file.

    Binary PLY (what :func:`o3d_fluidsurf.io.write_mesh` writes) and binary STL are
    checked from their headers: the file size must be exactly what the header's
    counts imply for a triangle mesh, and every PLY face must have three corners.
    Other formats are loaded with Open3D and must hold at least one triangle.

    Returns
    -------
    reason : None if the file is complete, else why not (one line).
    """
    p = Path(path)
    try:
        size = p.stat().st_size
        if size == 0:
            return "empty file"
        with open(p, "rb") as fh:
            head = fh.read(4096)
        ext = p.suffix.lower()
        if ext == ".ply" and head.startswith(b"ply") and b"binary_" in head.split(b"end_header")[0]:
            return _check_binary_ply(p, head, size)
        if ext == ".stl" and not head[:5].lower().startswith(b"solid") and size >= 84:
            (n,) = struct.unpack_from("<I", head, 80)
            if n == 0:
                return "binary STL with no triangles"
            if size != 84 + 50 * n:
                return f"binary STL of {n:,} triangles should have {84 + 50 * n:,} bytes, has {size:,}"
            return None
    except OSError as exc:
        return f"cannot read ({exc.strerror or exc})"
    return _check_mesh_open3d(p)


def _check_binary_ply(p: Path, head: bytes, size: int) -> str | None:
    end = head.find(b"end_header")
    if end < 0:
        return "PLY header without end_header in the first 4 KiB"
    body = end + len(b"end_header")
    body += 2 if head[body : body + 2] == b"\r\n" else 1
    if b"binary_little_endian" not in head[:end]:
        return _check_mesh_open3d(p)  # big-endian PLY: rare, let Open3D judge
    elements: list[list[Any]] = []  # [name, count, fixed bytes, list (count size, index size) or None]
    for line in head[:end].decode("ascii", errors="replace").splitlines():
        w = line.split()
        if not w:
            continue
        if w[0] == "element" and len(w) == 3:
            elements.append([w[1], int(w[2]), 0, None])
        elif w[0] == "property" and elements:
            if w[1] == "list" and len(w) == 5:
                elements[-1][3] = (_PLY_TYPES[w[2]], _PLY_TYPES[w[3]])
            elif len(w) == 3:
                elements[-1][2] += _PLY_TYPES[w[1]]
    counts = {e[0]: e[1] for e in elements}
    if counts.get("vertex", 0) <= 0 or counts.get("face", 0) <= 0:
        return f"PLY with {counts.get('vertex', 0)} vertices and {counts.get('face', 0)} faces"
    offset = body
    for name, count, fixed, lst in elements:
        if lst is None:
            offset += count * fixed
            continue
        csize, isize = lst
        if fixed:
            return _check_mesh_open3d(p)  # list plus other face properties: not our writer's layout
        # triangles only: each face is a count (= 3) followed by three indices
        stride = csize + 3 * isize
        if offset + count * stride != size:
            return f"PLY of {counts['vertex']:,} vertices and {count:,} triangles should have {offset + count * stride:,} bytes, has {size:,}"
        with open(p, "rb") as fh:
            fh.seek(offset)
            table = np.frombuffer(fh.read(count * stride), dtype=np.uint8).reshape(count, stride)
        corners = table[:, :csize].copy().view(f"<u{csize}").reshape(-1)
        if not (corners == 3).all():
            return f"PLY {name} {int(np.flatnonzero(corners != 3)[0])} is not a triangle"
        offset += count * stride
    if offset != size:
        return f"PLY should have {offset:,} bytes, has {size:,}"
    return None


def _check_mesh_open3d(p: Path) -> str | None:
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(os.fspath(p))
    if len(mesh.triangles) == 0:
        return "Open3D reads no triangles"
    return None


def stale_temp_files(target: str | os.PathLike[str]) -> list[Path]:
    """Temporary files :func:`o3d_fluidsurf.io.atomic_output` may have left for ``target``.

    The atomic writer stages ``dir/name.ext`` as ``dir/.name.tmpXXXXXXXX.ext`` (mkstemp's
    eight random characters); a killed run leaves such files behind.
    """
    t = Path(target)
    rx = re.compile(re.escape(f".{t.stem}.tmp") + r"[A-Za-z0-9_]{8}" + re.escape(t.suffix))
    try:
        names = os.listdir(t.parent)
    except OSError:
        return []
    return sorted(t.parent / n for n in names if rx.fullmatch(n))


def outputs_complete(paths: Sequence[Path]) -> str | None:
    """None when every output exists and passes its check, else the first problem."""
    for out in paths:
        if not out.exists():
            return f"{out} missing"
        reason = check_vdb_file(out) if out.suffix.lower() == ".vdb" else check_mesh_file(out)
        if reason is not None:
            return f"{out}: {reason}"
    return None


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
    particles : int or None, particle count (None when skipped or unreadable).
    voxel_size : float or None, the Δx used.
    seconds : float, wall time of the frame in its worker (read, reconstruct, write).
    outputs : tuple of Path, files written (or found complete, when skipped).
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


@dataclasses.dataclass(frozen=True)
class _ModelRef:
    """A model that workers can load: None (shipped), a path, or serialised weights."""

    key: str
    path: str | None = None
    blob: bytes | None = None

    @classmethod
    def of(cls, model: FluidSDFNet | str | os.PathLike[str] | None) -> _ModelRef:
        if model is None:
            return cls("shipped")
        if isinstance(model, (str, os.PathLike)):
            path = os.path.abspath(os.fspath(model))
            if not os.path.isfile(path):  # said once here, not once per frame by every worker
                from .errors import ModelError

                raise ModelError(f"model file {os.fspath(model)!r} does not exist")
            return cls(f"path:{path}", path=path)
        from .network import FluidSDFNet

        if isinstance(model, FluidSDFNet):
            import torch

            buf = _io.BytesIO()
            torch.save(model, buf)
            blob = buf.getvalue()
            return cls(f"blob:{hashlib.sha256(blob).hexdigest()}", blob=blob)
        from .errors import ModelError

        raise ModelError(f"model must be a FluidSDFNet, a path to a model file or None, got {type(model).__name__}")

    def load(self) -> FluidSDFNet:
        from .network import load_model

        if self.blob is not None:
            import torch

            return torch.load(_io.BytesIO(self.blob), weights_only=False).eval()
        return load_model(self.path)


@dataclasses.dataclass(frozen=True)
class _FrameTask:
    """Everything a worker needs for one frame (picklable)."""

    frame: Frame
    voxel_size: float | None  # None only while planning
    params: ReconstructionParams
    model: _ModelRef
    device: Device
    threads: int | None
    vdb: str | None
    mesh: str | None
    attributes: tuple[str, ...]
    keep_surface: bool
    # The source and outputs as the caller wrote them; the paths above are absolute,
    # since a Dask worker runs in another directory (or on another machine).
    given_source: str = ""
    given_outputs: tuple[Path, ...] = ()


# Per worker process: the loaded models (so each is read once per worker) and the torch
# thread count its executor chose.
_MODELS: dict[str, FluidSDFNet] = {}
_WORKER_THREADS: int | None = None


def _thread_env(threads: int) -> dict[str, str]:
    """Environment capping the OpenMP/BLAS/numba pools of a worker (Open3D and pymeshlab use OpenMP)."""
    return {
        v: str(threads) for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")
    }


def _worker_init(threads: int) -> None:
    """Initializer of spawned worker processes: cap every thread pool before it starts."""
    global _WORKER_THREADS
    _WORKER_THREADS = threads
    os.environ.update(_thread_env(threads))
    if "numba" in sys.modules:
        # Importing this initializer imported numba with the default thread count. numba
        # rereads NUMBA_* at its next compile and refuses a new thread count once its
        # threads run: apply the cap now, before any kernel launches them.
        import numba

        from ._kernels import _LAYER

        os.environ.setdefault("NUMBA_THREADING_LAYER", _LAYER)
        numba.core.config.reload_config()


def _default_threads() -> int | None:
    if _WORKER_THREADS is not None:
        return _WORKER_THREADS
    try:  # inside a Dask worker: share the machine's cores among its task threads
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return None
    return max(1, (os.cpu_count() or 1) // max(1, int(worker.state.nthreads)))


def read_frame(source: Any, attributes: Sequence[str] = ()) -> tuple[np.ndarray, Any]:
    """Positions and particle data of one frame.

    The one adapter between sequences and the particle readers: with attributes asked
    for, ``o3d_fluidsurf.io.read_particle_data`` (positions plus per-particle
    attributes) is used; otherwise :func:`o3d_fluidsurf.io.read_particles`.

    Returns
    -------
    positions : (N, 3) float64.
    particles : what :func:`o3d_fluidsurf.outputs.write_frame` takes as ``particles``
        (the reader's data object, or the positions).
    """
    from . import io as fio

    if not isinstance(source, Path):
        return source, source
    reader = getattr(fio, "read_particle_data", None)
    if attributes and reader is not None:
        data = reader(source)
        return np.asarray(data.positions, dtype=np.float64), data
    positions = fio.read_particles(source)
    return positions, positions


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling (to come back from a worker), else a RuntimeError saying what it was."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def _process_frame(task: _FrameTask) -> FrameResult:
    """Read, reconstruct and write one frame; every failure becomes a failed result."""
    t0 = time.perf_counter()
    frame = task.frame
    base = {
        "index": frame.index,
        "number": frame.number,
        "label": frame.label,
        "source": frame.describe(),
        "voxel_size": task.voxel_size,
    }
    n: int | None = None
    try:
        positions, particles = read_frame(frame.source, task.attributes)
        n = int(positions.shape[0])
        from .outputs import check_attributes, write_frame
        from .reconstruct import reconstruct

        if task.attributes:
            # a misspelt name fails here, not after a whole reconstruction
            check_attributes(particles, task.attributes, vdb_path=task.vdb, mesh_path=task.mesh)

        net = _MODELS.get(task.model.key)
        if net is None:
            net = _MODELS[task.model.key] = task.model.load()
        threads = task.threads if task.threads is not None else _default_threads()
        surface = reconstruct(
            positions, task.voxel_size, params=task.params, model=net, device=task.device, threads=threads
        )
        written: list[Path] = []
        if task.vdb is not None or task.mesh is not None:
            written = write_frame(
                surface, vdb_path=task.vdb, mesh_path=task.mesh, particles=particles, attributes=task.attributes
            )
    except Exception as exc:
        return FrameResult(**base, status="failed", error=_portable(exc), particles=n, seconds=time.perf_counter() - t0)
    return FrameResult(
        **base,
        status="done",
        surface=surface if task.keep_surface else None,
        particles=n,
        seconds=time.perf_counter() - t0,
        outputs=tuple(written),
    )


# ------------------------------------------------------------------------- executors
class _Future(Protocol):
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

    def submit(self, fn: Callable[[_FrameTask], FrameResult], task: _FrameTask) -> _Future:
        """Start ``fn(task)``; the inline executor runs it when the result is asked for."""
        return _Deferred(fn, self._with_threads(task))

    def _with_threads(self, task: _FrameTask) -> _FrameTask:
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
    def __init__(self, fn: Callable[[_FrameTask], FrameResult], task: _FrameTask) -> None:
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
            initargs=(threads,),
        )
        self.description = f"on {jobs} worker processes × {threads} torch thread{'s' if threads > 1 else ''}"

    def submit(self, fn: Callable[[_FrameTask], FrameResult], task: _FrameTask) -> _Future:
        return self.pool.submit(fn, self._with_threads(task))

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
                    n_workers=n_local,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address=None,
                    silence_logs=logging.ERROR,
                    env=_thread_env(self.threads),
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
            self.description = f"on the Dask cluster of {scheduler.scheduler.address}: {self.workers} task threads"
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

    def submit(self, fn: Callable[[_FrameTask], FrameResult], task: _FrameTask) -> _Future:
        key = f"o3d-fluidsurf-frame-{task.frame.label}-{os.urandom(4).hex()}"
        return self.client.submit(fn, self._with_threads(task), key=key, pure=False)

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
    _check_executor_args(jobs, scheduler, dask_local, threads)
    if scheduler is not None or dask_local is not None:
        return _DaskExecutor(scheduler, dask_local, threads)
    if jobs > 1:
        return _ProcessExecutor(jobs, threads)
    return FrameExecutor(threads)


def _check_executor_args(jobs: Any, scheduler: Any, dask_local: Any, threads: Any) -> None:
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


# --------------------------------------------------------------------------- running
@dataclasses.dataclass(frozen=True)
class _Plan:
    """The sequence's frames, each a task to run or an already complete result.

    ``removed_temps`` are the stale temporary files of earlier, killed runs that
    planning deleted (see :func:`stale_temp_files`).
    """

    items: list[_FrameTask | FrameResult]
    removed_temps: tuple[Path, ...] = ()

    @property
    def todo(self) -> int:
        return sum(isinstance(i, _FrameTask) for i in self.items)

    def with_voxel_size(self, voxel_size: float) -> _Plan:
        items = [dataclasses.replace(i, voxel_size=voxel_size) if isinstance(i, _FrameTask) else i for i in self.items]
        return _Plan(items, self.removed_temps)


def sequence_voxel_size(frames: Sequence[Frame]) -> tuple[float, Frame]:
    """One Δx for a whole sequence: :func:`suggest_voxel_size` of its first readable frame.

    Returns
    -------
    voxel_size : float, and the frame it was suggested from.
    """
    from .particles import suggest_voxel_size

    first_error: BaseException | None = None
    for frame in frames:
        try:
            positions, _ = read_frame(frame.source)
            return suggest_voxel_size(positions), frame
        except (FluidSurfError, OSError) as exc:
            first_error = first_error or exc
    raise InputError(f"no frame is readable to suggest a voxel size from (first error: {first_error})")


def _plan(
    frames: Sequence[Frame],
    voxel_size: float | None,
    *,
    params: ReconstructionParams,
    model: _ModelRef,
    device: Device,
    threads: int | None,
    vdb: str | None,
    mesh: str | None,
    attributes: tuple[str, ...],
    skip_existing: bool,
    keep_surfaces: bool,
) -> _Plan:
    """Decide per frame what to do; create output directories, remove stale temporaries.

    A frame is skipped when ``skip_existing`` and all its outputs pass
    :func:`outputs_complete`. ``voxel_size`` may be None here and set later with
    :meth:`_Plan.with_voxel_size` (it is only suggested when some frame needs work).
    """
    if vdb is not None and mesh is not None:
        v0, m0 = output_path(vdb, frames[0]), output_path(mesh, frames[0])
        if os.path.abspath(v0) == os.path.abspath(m0):
            raise InputError(f"the VDB and the mesh pattern give the same file {v0}")
    items: list[_FrameTask | FrameResult] = []
    removed: list[Path] = []
    for f in frames:
        v = None if vdb is None else output_path(vdb, f)
        m = None if mesh is None else output_path(mesh, f)
        outs = [p for p in (v, m) if p is not None]
        for out in outs:
            if isinstance(f.source, Path) and out.exists() and os.path.samefile(out, f.source):
                raise InputError(f"output {out} would overwrite the input file of frame {f.label}")
            out.parent.mkdir(parents=True, exist_ok=True)
            # Only a run killed mid-write leaves these; nothing else uses the names.
            for tmp in stale_temp_files(out):
                try:
                    tmp.unlink()
                    removed.append(tmp)
                except FileNotFoundError:
                    pass
        if skip_existing and outs and outputs_complete(outs) is None:
            items.append(FrameResult(f.index, f.number, f.label, f.describe(), "skipped", outputs=tuple(outs)))
            continue
        absolute = dataclasses.replace(f, source=Path(os.path.abspath(f.source))) if isinstance(f.source, Path) else f
        items.append(
            _FrameTask(
                absolute,
                voxel_size,
                params,
                model,
                device,
                threads,
                None if v is None else os.path.abspath(v),
                None if m is None else os.path.abspath(m),
                attributes,
                keep_surfaces,
                f.describe(),
                tuple(outs),
            )
        )
    return _Plan(items, tuple(removed))


def _run(plan: _Plan, executor: FrameExecutor, *, own: bool) -> Iterator[FrameResult]:
    """Run the plan's tasks on ``executor``; results in frame order."""
    window = 1 if type(executor) is FrameExecutor else 2 * executor.workers
    pending: collections.deque[tuple[_FrameTask | FrameResult, _Future | None]] = collections.deque()
    items = iter(plan.items)
    finished = False

    def fill() -> None:
        while sum(f is not None for _, f in pending) < window:
            item = next(items, None)
            if item is None:
                return
            pending.append((item, executor.submit(_process_frame, item) if isinstance(item, _FrameTask) else None))

    try:
        fill()
        while pending:
            item, fut = pending.popleft()
            if fut is None:
                assert isinstance(item, FrameResult)
                result = item
            else:
                assert isinstance(item, _FrameTask)
                try:
                    result = fut.result()
                    result = dataclasses.replace(
                        result,
                        source=item.given_source or result.source,
                        outputs=item.given_outputs if result.outputs else (),
                    )
                except Exception as exc:  # the worker died (BrokenProcessPool, KilledWorker, ...)
                    f = item.frame
                    result = FrameResult(
                        f.index,
                        f.number,
                        f.label,
                        item.given_source or f.describe(),
                        "failed",
                        error=_portable(exc),
                        voxel_size=item.voxel_size,
                    )
            fill()
            yield result
        finished = True
    finally:
        if own:
            executor.close(cancel=not finished)


def reconstruct_sequence(
    frames: Iterable[Any] | str | os.PathLike[str],
    voxel_size: float | None = None,
    *,
    params: ReconstructionParams | None = None,
    model: FluidSDFNet | str | os.PathLike[str] | None = None,
    jobs: int = 1,
    scheduler: Any = None,
    dask_local: int | None = None,
    threads: int | None = None,
    device: Device = "auto",
    vdb: str | os.PathLike[str] | None = None,
    mesh: str | os.PathLike[str] | None = None,
    attributes: Sequence[str] = (),
    skip_existing: bool = False,
    keep_surfaces: bool = True,
) -> Iterator[FrameResult]:
    """Reconstruct every frame of a sequence with one voxel size; results in frame order.

    >>> for r in reconstruct_sequence("frames/fluid_{}.bgeo", vdb="out/surface_{}.vdb", jobs=2):
    ...     print(r.label, r.status, r.seconds)

    Parameters
    ----------
    frames : iterable of paths, (N, 3) arrays, Open3D point clouds or :class:`Frame`;
        or a pattern string with ``{}`` (see :func:`expand_pattern`).
    voxel_size : float or None, Δx for every frame. None: suggested from the first
        readable frame, so all frames share one grid spacing.
    params, model, device : as for :func:`o3d_fluidsurf.reconstruct`.
    jobs : int, worker processes on this machine (spawned; the model is loaded once per
        worker, torch uses ``max(1, cores // jobs)`` threads in each).
    scheduler : str or distributed.Client, run the frames on a Dask cluster instead.
    dask_local : int or None, run them on a Dask LocalCluster of this many workers.
    threads : int or None, torch threads per frame (default: see ``jobs``).
    vdb, mesh : output patterns with ``{}`` (the frame label; for unnamed frames the
        index); written atomically by the worker via
        :func:`o3d_fluidsurf.outputs.write_frame`.
    attributes : per-particle attributes to pass to ``write_frame``.
    skip_existing : frames whose outputs all exist and are complete are not redone
        (they come back with ``status="skipped"``).
    keep_surfaces : return each FluidSurface in its result (from worker processes it
        is pickled back; pass False when only the files are wanted).

    Returns
    -------
    results : iterator of FrameResult, one per frame, in frame order. A frame that
        fails (unreadable file, ...) yields a result with ``status="failed"`` and the
        ``error``; the others go on. Arguments are checked before this returns; the
        workers start when iteration starts and stop when it ends (or is abandoned).
    """
    from .particles import check_voxel_size

    frame_list = _as_frames(frames)
    params = ReconstructionParams() if params is None else params
    if not isinstance(params, ReconstructionParams):
        raise InputTypeError(f"params must be a ReconstructionParams, got {type(params).__name__}")
    if voxel_size is not None:
        voxel_size = check_voxel_size(voxel_size)
    model_ref = _ModelRef.of(model)
    attrs = _check_attributes(attributes)
    vdb_s = None if vdb is None else os.fspath(vdb)
    mesh_s = None if mesh is None else os.fspath(mesh)
    for pat, what in ((vdb_s, "vdb"), (mesh_s, "mesh")):
        if pat is not None:
            _split_pattern(pat, f"{what} pattern")
    # checked now, started lazily (an unused iterator must not leave processes behind)
    make_executor_args = {"jobs": jobs, "scheduler": scheduler, "dask_local": dask_local, "threads": threads}
    _check_executor_args(jobs, scheduler, dask_local, threads)

    def generate() -> Iterator[FrameResult]:
        plan = _plan(
            frame_list,
            voxel_size,
            params=params,
            model=model_ref,
            device=device,
            threads=threads,
            vdb=vdb_s,
            mesh=mesh_s,
            attributes=attrs,
            skip_existing=skip_existing,
            keep_surfaces=keep_surfaces,
        )
        if plan.todo == 0:
            yield from plan.items  # type: ignore[misc]
            return
        if voxel_size is None:
            plan = plan.with_voxel_size(sequence_voxel_size(frame_list)[0])
        yield from _run(plan, make_executor(**make_executor_args), own=True)

    return generate()


def _check_attributes(attributes: Sequence[str]) -> tuple[str, ...]:
    if isinstance(attributes, str):
        raise InputTypeError("attributes must be a sequence of names, not one string (use [name] or name.split(','))")
    attrs = tuple(attributes)
    for a in attrs:
        if not isinstance(a, str) or not a:
            raise InputError(f"attribute names must be non-empty strings, got {a!r}")
    return attrs
