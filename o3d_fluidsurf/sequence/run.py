"""A sequence run: plan (voxel size, outputs to skip), execute, report."""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import os
from collections.abc import Callable, Generator, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from o3d_fluidsurf._types import Device
from o3d_fluidsurf.errors import FluidSurfError, InputError, InputTypeError
from o3d_fluidsurf.formats.checks import outputs_complete, remove_stale_temp_files
from o3d_fluidsurf.formats.lock import output_lock
from o3d_fluidsurf.ops.mesh_options import MeshOptions
from o3d_fluidsurf.params import ReconstructionParams
from o3d_fluidsurf.sequence.executors import (
    FrameExecutor,
    FrameTask,
    Future,
    ModelRef,
    check_executor_args,
    default_threads,
    make_executor,
    portable,
    process_frame,
    read_frame,
)
from o3d_fluidsurf.sequence.frames import (
    Frame,
    FrameResult,
    SequenceStart,
    as_frames,
    output_path,
    split_pattern,
)

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

    from o3d_fluidsurf.model.network import FluidSDFNet
    from o3d_fluidsurf.model.one_pass import OnePassSDFNet


# --------------------------------------------------------------------------- running
@dataclasses.dataclass(frozen=True)
class _Plan:
    """The sequence's frames, each a task to run or an already complete result.

    ``removed_temps`` are the stale temporary files of earlier, killed runs that
    planning deleted (see :func:`~o3d_fluidsurf.formats.checks.stale_temp_files`).
    """

    items: list[FrameTask | FrameResult]
    removed_temps: tuple[Path, ...] = ()

    @property
    def todo(self) -> int:
        return sum(isinstance(i, FrameTask) for i in self.items)

    def with_voxel_size(self, voxel_size: float) -> _Plan:
        items = [dataclasses.replace(i, voxel_size=voxel_size) if isinstance(i, FrameTask) else i for i in self.items]
        return _Plan(items, self.removed_temps)


def sequence_voxel_size(frames: Sequence[Frame], params: ReconstructionParams | None = None) -> tuple[float, Frame]:
    """One Δx for a whole sequence: :func:`suggest_voxel_size` of its first readable frame.

    With a particle domain (``params.particle_aabb``), of the particles inside it, as
    every frame is reconstructed from those only.

    Returns
    -------
    voxel_size : float, and the frame it was suggested from.
    """
    from o3d_fluidsurf.structures.particles import suggest_voxel_size

    positions, frame = first_positions(frames, params, "suggest a voxel size from")
    return suggest_voxel_size(positions), frame


def first_positions(frames: Sequence[Frame], params: ReconstructionParams | None, why: str) -> tuple[np.ndarray, Frame]:
    """The positions ``(N, 3) float64`` of the first readable frame (inside the particle
    domain, if any), and that frame; ``why`` completes the error when none is readable."""
    from o3d_fluidsurf.structures.particles import crop_to_aabb

    box = None if params is None else params.particle_aabb
    first_error: BaseException | None = None
    for frame in frames:
        try:
            positions, _ = read_frame(frame.source, aabb=box)
            if box is not None:
                positions, _dropped = crop_to_aabb(positions, *box)
            return positions, frame
        except (FluidSurfError, OSError) as exc:
            first_error = first_error or exc
    raise InputError(f"no frame is readable to {why} (first error: {first_error})")


def _output_folders(frames: Sequence[Frame], patterns: Sequence[str | None]) -> list[Path]:
    """The folders the outputs go to, created."""
    folders = {output_path(p, f).parent for f in frames for p in patterns if p is not None}
    for folder in folders:
        folder.mkdir(parents=True, exist_ok=True)
    return sorted(folders)


def _plan(
    frames: Sequence[Frame],
    voxel_size: float | None,
    *,
    params: ReconstructionParams,
    model: ModelRef,
    device: Device,
    threads: int | None,
    vdb: str | None,
    mesh: str | None,
    attributes: tuple[str, ...],
    skip_existing: bool,
    keep_surfaces: bool,
    mesh_options: MeshOptions | None = None,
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
    items: list[FrameTask | FrameResult] = []
    removed: list[Path] = []
    for f in frames:
        v = None if vdb is None else output_path(vdb, f)
        m = None if mesh is None else output_path(mesh, f)
        outs = [p for p in (v, m) if p is not None]
        for out in outs:
            if isinstance(f.source, Path) and out.exists() and os.path.samefile(out, f.source):
                raise InputError(f"output {out} would overwrite the input file of frame {f.label}")
            out.parent.mkdir(parents=True, exist_ok=True)
            # Only a run killed mid-write leaves these (a live run's carry its PID and stay).
            removed += remove_stale_temp_files([out])
        if skip_existing and outs and outputs_complete(outs) is None:
            items.append(FrameResult(f.index, f.number, f.label, f.describe(), "skipped", outputs=tuple(outs)))
            continue
        absolute = dataclasses.replace(f, source=Path(os.path.abspath(f.source))) if isinstance(f.source, Path) else f
        items.append(
            FrameTask(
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
                mesh_options,
            )
        )
    return _Plan(items, tuple(removed))


def _run(
    plan: _Plan, executor: FrameExecutor, *, own: bool, pipelined: bool = False
) -> Generator[FrameResult, None, None]:
    """Run the plan's tasks on ``executor``; results in frame order.

    ``pipelined`` and the executor is this process's: read, reconstruct and write overlap
    across frames (:mod:`o3d_fluidsurf.sequence.pipeline`); the same files result.
    """
    if pipelined and type(executor) is FrameExecutor:
        yield from _run_pipelined(plan, executor)
        return
    window = 1 if type(executor) is FrameExecutor else 2 * executor.workers
    pending: collections.deque[tuple[FrameTask | FrameResult, Future | None]] = collections.deque()
    items = iter(plan.items)
    finished = False

    def fill() -> None:
        while sum(f is not None for _, f in pending) < window:
            item = next(items, None)
            if item is None:
                return
            pending.append((item, executor.submit(process_frame, item) if isinstance(item, FrameTask) else None))

    try:
        fill()
        while pending:
            item, fut = pending.popleft()
            if fut is None:
                assert isinstance(item, FrameResult)
                result = item
            else:
                assert isinstance(item, FrameTask)
                try:
                    result = item.as_given(fut.result())
                except Exception as exc:  # the worker died (BrokenProcessPool, KilledWorker, ...)
                    f = item.frame
                    result = FrameResult(
                        f.index,
                        f.number,
                        f.label,
                        item.given_source or f.describe(),
                        "failed",
                        error=portable(exc),
                        voxel_size=item.voxel_size,
                    )
            fill()
            yield result
        finished = True
    finally:
        if own:
            executor.close(cancel=not finished)


def _run_pipelined(plan: _Plan, executor: FrameExecutor) -> Generator[FrameResult, None, None]:
    """The plan's results in frame order, its tasks through one pipeline in this process."""
    from o3d_fluidsurf.sequence.pipeline import pipelined_results

    tasks = [executor.with_threads(i) for i in plan.items if isinstance(i, FrameTask)]
    results = pipelined_results(tasks, lambda t: t.threads if t.threads is not None else default_threads())
    with contextlib.closing(results):
        for item in plan.items:
            if isinstance(item, FrameResult):
                yield item
                continue
            yield item.as_given(next(results))


def reconstruct_sequence(
    frames: Iterable[Any] | str | os.PathLike[str],
    voxel_size: float | None = None,
    *,
    params: ReconstructionParams | None = None,
    model: FluidSDFNet | OnePassSDFNet | str | os.PathLike[str] | None = None,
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
    mesh_options: MeshOptions | None = None,
    on_start: Callable[[SequenceStart], None] | None = None,
    pipelined: bool = True,
) -> Generator[FrameResult, None, None]:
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
        :func:`o3d_fluidsurf.formats.frame.write_frame`.
    attributes : per-particle attributes to pass to ``write_frame``.
    skip_existing : frames whose outputs all exist and are complete are not redone
        (they come back with ``status="skipped"``).
    mesh_options : MeshOptions or None, for every frame's mesh (see
        :meth:`o3d_fluidsurf.FluidSurface.to_mesh`); each result's ``mesh`` says what
        they did. A particle domain goes in ``params.particle_aabb`` and applies to
        every frame alike (also to the frame the voxel size is suggested from).
    keep_surfaces : return each FluidSurface in its result (from worker processes it
        is pickled back; pass False when only the files are wanted).
    on_start : called once with a :class:`SequenceStart` when the run has planned (frames
        to do, stale temporaries removed, the voxel size and where it came from, the
        executor), before the first result: what a progress display needs up front.
    pipelined : with the frames in this process (``jobs=1``, no Dask): frame i+1 is read
        while frame i reconstructs and frame i−1 is written, one frame in each stage
        (:mod:`o3d_fluidsurf.sequence.pipeline`); the same files as ``False``, which runs
        each frame's read, reconstruction and write one after the other.

    Returns
    -------
    results : iterator of FrameResult, one per frame, in frame order. A frame that
        fails (unreadable file, ...) yields a result with ``status="failed"`` and the
        ``error``; the others go on. Arguments are checked before this returns; the
        workers start when iteration starts and stop when it ends (or is abandoned).
    """
    from o3d_fluidsurf.structures.particles import check_voxel_size

    frame_list = as_frames(frames)
    params = ReconstructionParams() if params is None else params
    if not isinstance(params, ReconstructionParams):
        raise InputTypeError(f"params must be a ReconstructionParams, got {type(params).__name__}")
    if voxel_size is not None:
        voxel_size = check_voxel_size(voxel_size)
    model_ref = ModelRef.of(model)
    attrs = _check_attributes(attributes)
    if not isinstance(pipelined, bool):
        raise InputTypeError(f"pipelined must be a bool, got {type(pipelined).__name__}")
    if mesh_options is not None and not isinstance(mesh_options, MeshOptions):
        raise InputTypeError(f"mesh_options must be a MeshOptions, got {type(mesh_options).__name__}")
    vdb_s = None if vdb is None else os.fspath(vdb)
    mesh_s = None if mesh is None else os.fspath(mesh)
    for pat, what in ((vdb_s, "vdb"), (mesh_s, "mesh")):
        if pat is not None:
            split_pattern(pat, f"{what} pattern")
    # checked now, started lazily (an unused iterator must not leave processes behind)
    make_executor_args = {"jobs": jobs, "scheduler": scheduler, "dask_local": dask_local, "threads": threads}
    check_executor_args(jobs, scheduler, dask_local, threads)

    plan_args = {
        "params": params,
        "model": model_ref,
        "device": device,
        "threads": threads,
        "vdb": vdb_s,
        "mesh": mesh_s,
        "attributes": attrs,
        "skip_existing": skip_existing,
        "keep_surfaces": keep_surfaces,
        "mesh_options": mesh_options,
    }
    return _generate(_Request(frame_list, voxel_size, plan_args, make_executor_args, on_start, pipelined))


@dataclasses.dataclass(frozen=True)
class _Request:
    """A checked :func:`reconstruct_sequence` call: its frames, Δx (None: suggested), the
    keywords of :func:`_plan` and :func:`make_executor`, the callback, the pipeline switch."""

    frames: list[Frame]
    voxel_size: float | None
    plan_args: dict[str, Any]
    executor_args: dict[str, Any]
    on_start: Callable[[SequenceStart], None] | None
    pipelined: bool


def _generate(request: _Request) -> Generator[FrameResult, None, None]:
    """:func:`reconstruct_sequence`'s results. One run per output folder: a second one
    is refused, and stale temporaries are only removed while this run holds the lock."""
    frame_list, plan_args = request.frames, request.plan_args
    with output_lock(_output_folders(frame_list, (plan_args["vdb"], plan_args["mesh"])), "sequence"):
        yield from _planned(request)
        # again at the end: a killed run's workers can outlive it by a moment, and their
        # temporaries count as live while they do
        patterns = [p for p in (plan_args["vdb"], plan_args["mesh"]) if p is not None]
        remove_stale_temp_files([output_path(p, f) for f in frame_list for p in patterns])


def _planned(request: _Request) -> Generator[FrameResult, None, None]:
    frame_list, voxel_size, plan_args = request.frames, request.voxel_size, request.plan_args
    executor_args, on_start = request.executor_args, request.on_start
    params: ReconstructionParams = plan_args["params"]
    plan = _plan(frame_list, voxel_size, **plan_args)
    start = SequenceStart(tuple(frame_list), plan.todo, plan.removed_temps)
    if plan.todo == 0:
        if on_start is not None:
            on_start(start)
        yield from plan.items  # type: ignore[misc]
        return
    from o3d_fluidsurf.engine.budget import check_voxel_range  # the engine loads torch: not at import
    from o3d_fluidsurf.structures.particles import suggest_voxel_size

    # the first readable frame, read once: the suggested voxel size, and a voxel size the
    # grid cannot hold fails now, once, not in every frame
    positions, first = first_positions(frame_list, params, "suggest or check the voxel size on")
    dx, source = (voxel_size, None) if voxel_size is not None else (suggest_voxel_size(positions), first)
    check_voxel_range(positions, dx, doubling=params.doubling)
    plan = plan.with_voxel_size(dx)
    executor = make_executor(**executor_args)
    if on_start is not None:
        try:
            on_start(
                dataclasses.replace(
                    start,
                    voxel_size=dx,
                    voxel_size_from=source,
                    executor=executor.description,
                    warnings=tuple(getattr(executor, "warnings", ())),
                )
            )
        except BaseException:
            executor.close(cancel=True)
            raise
    yield from _run(plan, executor, own=True, pipelined=request.pipelined)


def _check_attributes(attributes: Sequence[str]) -> tuple[str, ...]:
    if isinstance(attributes, str):
        raise InputTypeError("attributes must be a sequence of names, not one string (use [name] or name.split(','))")
    attrs = tuple(attributes)
    for a in attrs:
        if not isinstance(a, str) or not a:
            raise InputError(f"attribute names must be non-empty strings, got {a!r}")
    return attrs
