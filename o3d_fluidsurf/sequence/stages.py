"""One frame's work in three stages — read, reconstruct, write — and the task that carries it.

:func:`o3d_fluidsurf.sequence.executors.process_frame` runs the three one after the
other (in a worker process, on Dask, or in this process with ``pipelined=False``);
:mod:`o3d_fluidsurf.sequence.pipeline` overlaps them across frames (frame i+1 read while
frame i reconstructs and frame i−1 is written). Both call the same functions below, so
they write the same files.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io as _io
import os
import pickle
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from o3d_fluidsurf._types import Device
from o3d_fluidsurf.errors import InputWarning, Interrupted
from o3d_fluidsurf.formats.particle_files import read_particle_data, read_particles
from o3d_fluidsurf.ops.mesh_options import MeshOptions
from o3d_fluidsurf.params import ReconstructionParams
from o3d_fluidsurf.sequence.frames import Frame, FrameResult

if TYPE_CHECKING:  # pragma: no cover
    from o3d_fluidsurf.model.network import FluidSDFNet
    from o3d_fluidsurf.model.one_pass import OnePassSDFNet
    from o3d_fluidsurf.surface import FluidSurface


@dataclasses.dataclass(frozen=True)
class ModelRef:
    """A model that workers can load: None (the default member), a shipped name, a path, or serialised weights."""

    key: str
    path: str | None = None
    blob: bytes | None = None

    @classmethod
    def of(cls, model: FluidSDFNet | OnePassSDFNet | str | os.PathLike[str] | None) -> ModelRef:
        from o3d_fluidsurf.model import registry

        if model is None:
            return cls("shipped")
        if isinstance(model, (str, os.PathLike)):
            # Names and paths are resolved and the file read once here, so that an unknown
            # name or a missing, corrupt or foreign file is one error before any frame
            # (and before any output), not one per frame from every worker.
            from o3d_fluidsurf.model.checkpoints import load_model

            path, _ = registry.resolve(model)
            load_model(model, None)  # any head: the engine checks it against the parameters
            absolute = os.path.abspath(os.fspath(path))
            return cls(f"path:{absolute}", path=absolute)
        from o3d_fluidsurf.model.network import FluidSDFNet
        from o3d_fluidsurf.model.one_pass import OnePassSDFNet

        if isinstance(model, (FluidSDFNet, OnePassSDFNet)):
            import torch

            buf = _io.BytesIO()
            torch.save(model, buf)
            blob = buf.getvalue()
            return cls(f"blob:{hashlib.sha256(blob).hexdigest()}", blob=blob)
        from o3d_fluidsurf.errors import ModelError

        raise ModelError(
            f"model must be a FluidSDFNet or OnePassSDFNet, a shipped model's name ({registry.choices_text()}), a path to a model "
            f"file or None, got {type(model).__name__}"
        )

    def load(self) -> FluidSDFNet | OnePassSDFNet:
        from o3d_fluidsurf.model.checkpoints import load_model

        if self.blob is not None:
            import torch

            return torch.load(_io.BytesIO(self.blob), weights_only=False).eval()
        return load_model(self.path, None)


@dataclasses.dataclass(frozen=True)
class FrameTask:
    """Everything a worker needs for one frame (picklable)."""

    frame: Frame
    voxel_size: float | None  # None only while planning
    params: ReconstructionParams
    model: ModelRef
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
    mesh_options: MeshOptions | None = None

    def as_given(self, result: FrameResult) -> FrameResult:
        """``result`` with the source and outputs named as the caller wrote them."""
        outputs = self.given_outputs if result.outputs else ()
        return dataclasses.replace(result, source=self.given_source or result.source, outputs=outputs)


# Per process: the loaded models, so each is read once per worker (or per sequence here).
_MODELS: dict[str, FluidSDFNet | OnePassSDFNet] = {}


def read_frame(source: Any, attributes: Sequence[str] = (), aabb: Any = None) -> tuple[np.ndarray, Any]:
    """Positions and particle data of one frame.

    The one adapter between sequences and the particle readers: with attributes asked
    for, ``o3d_fluidsurf.formats.particle_files.read_particle_data`` (positions plus per-particle
    attributes) is used; otherwise :func:`o3d_fluidsurf.formats.particle_files.read_particles`.
    With a particle domain ``aabb``, non-finite positions are read as they are (the
    reconstruction drops them); with attributes too, the reader drops the particles
    outside the box (their count is the data's ``dropped``).

    Returns
    -------
    positions : (N, 3) float64.
    particles : what :func:`o3d_fluidsurf.formats.frame.write_frame` takes as ``particles``
        (the reader's data object, or the positions).
    """
    if not isinstance(source, Path):
        return source, source
    if attributes:
        data = read_particle_data(source, aabb=aabb)
        return np.asarray(data.positions, dtype=np.float64), data
    positions = read_particles(source, finite=aabb is None)
    return positions, positions


def portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling (to come back from a worker), else a RuntimeError saying what it was."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")


@dataclasses.dataclass(frozen=True)
class FrameData:
    """A frame as read: ``positions`` (N, 3) float64, ``particles`` (what ``write_frame``
    takes), and the seconds the read took."""

    positions: np.ndarray
    particles: Any
    seconds: float

    @property
    def count(self) -> int:
        return int(self.positions.shape[0])


def read_stage(task: FrameTask) -> FrameData:
    """Read the task's frame; a misspelt attribute fails here, before any reconstruction."""
    t0 = time.perf_counter()
    positions, particles = read_frame(task.frame.source, task.attributes, task.params.particle_aabb)
    if task.attributes:
        from o3d_fluidsurf.formats.frame import check_attributes

        check_attributes(particles, task.attributes, vdb_path=task.vdb, mesh_path=task.mesh)
    return FrameData(positions, particles, time.perf_counter() - t0)


def reconstruct_stage(task: FrameTask, data: FrameData, threads: int | None, *, quiet: bool = True) -> FluidSurface:
    """The frame's :class:`~o3d_fluidsurf.FluidSurface` with the task's model (loaded once
    per process), on ``threads`` torch threads (None: torch's setting).

    ``quiet``: InputWarnings are silenced here (the sequence checked its voxel size on the
    first frame and warned there, once). ``warnings.catch_warnings`` swaps the process's
    filters, so a caller that reconstructs in a thread of its own passes False and
    filters them for that thread (see :mod:`o3d_fluidsurf.sequence.pipeline`).
    """
    from o3d_fluidsurf.engine.reconstruct import reconstruct

    net = _MODELS.get(task.model.key)
    if net is None:
        net = _MODELS[task.model.key] = task.model.load()
    with warnings.catch_warnings() if quiet else contextlib.nullcontext():
        if quiet:
            warnings.simplefilter("ignore", InputWarning)
        return reconstruct(
            data.positions, task.voxel_size, params=task.params, model=net, device=task.device, threads=threads
        )


def write_stage(task: FrameTask, data: FrameData, surface: FluidSurface) -> list[Path]:
    """Write the frame's VDB and mesh (meshing included) atomically; the files written."""
    if task.vdb is None and task.mesh is None:
        return []
    from o3d_fluidsurf.formats.frame import write_frame

    return write_frame(
        surface,
        vdb_path=task.vdb,
        mesh_path=task.mesh,
        particles=data.particles,
        attributes=task.attributes,
        mesh_options=task.mesh_options,
    )


def _base(task: FrameTask) -> dict[str, Any]:
    frame = task.frame
    return {
        "index": frame.index,
        "number": frame.number,
        "label": frame.label,
        "source": frame.describe(),
        "voxel_size": task.voxel_size,
    }


def done_result(
    task: FrameTask, data: FrameData, surface: FluidSurface, written: Sequence[Path], seconds: float
) -> FrameResult:
    """The result of a frame that was read, reconstructed and written in ``seconds``."""
    dropped = int(surface.stats.get("particles_dropped", 0))
    return FrameResult(
        **_base(task),
        status="done",
        surface=surface if task.keep_surface else None,
        particles=data.count - dropped,  # those reconstructed
        seconds=seconds,
        outputs=tuple(written),
        particles_dropped=dropped + int(getattr(data.particles, "dropped", 0)),
        mesh=surface.stats.get("mesh") if task.mesh is not None and task.mesh_options is not None else None,
    )


def interrupt_in(exc: BaseException) -> Interrupted | None:
    """The :class:`~o3d_fluidsurf.errors.Interrupted` behind ``exc``, if a signal caused it.

    A signal whose handler raises inside an extension's code does not come out as
    itself: pybind11's module initialisation turns it into ``ImportError: initialization
    failed`` (seen when SIGTERM hit the first frame's ``import open3d``), numba's
    dispatcher into a SystemError; both keep it as their cause. Such a frame was not a
    failed frame: the run is being interrupted.
    """
    seen = 0
    e: BaseException | None = exc
    while e is not None and seen < 8:
        if isinstance(e, Interrupted):
            return e
        e = e.__cause__ or e.__context__
        seen += 1
    return None


def failed_result(task: FrameTask, exc: BaseException, particles: int | None, seconds: float) -> FrameResult:
    """The result of a frame that failed with ``exc`` after ``seconds``."""
    return FrameResult(**_base(task), status="failed", error=portable(exc), particles=particles, seconds=seconds)
