"""Command line: ``o3d-fluidsurf reconstruct INPUT [-o OUT.vdb] [--mesh OUT.ply]`` and
``o3d-fluidsurf sequence 'frames/fluid_{}.bgeo' -o 'out/surface_{}.vdb' [...]``.

Exit codes: 0 success (``sequence``: every frame done or skipped), 1 some frames of a
sequence failed (each named on stderr, the others written) or an unexpected failure
(also one line; set ``O3D_FLUIDSURF_DEBUG=1`` for the traceback), 2 bad input or usage
(one ``o3d-fluidsurf: error: ...`` line on stderr, no output file left behind), 3
``--check-mesh`` found a mesh not closed, not manifold, not consistently oriented or
self-intersecting (the files are written), 4 an output could not be written (no space,
quota, I/O error, a folder that is not writable; nothing partial is left), 5 another
sequence holds an output folder, 130 / 143 interrupted by SIGINT / SIGTERM (the staged
outputs removed).

Startup is kept cheap (``--help`` in well under 0.3 s): this module imports only the
standard library at the top; numpy, torch, Open3D and OpenVDB are imported inside the
commands.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from o3d_fluidsurf.cli.options import (
    DEBUG_ENV,
    EXIT_BUSY,
    EXIT_CODES,
    EXIT_IO,
    EXIT_MESH_CHECK,
    PROG,
    Parser,
    ParserExit,
    UsageError,
    VersionAction,
    add_domain_and_mesh_options,
    add_run_options,
    check_normals_format,
    parse_options,
    positive_float,
    positive_int,
    print_error,
)
from o3d_fluidsurf.cli.safety import (
    check_output_folders,
    cli_words,
    exit_now,
    interrupts_as_exceptions,
    is_io_error,
    one_line_warnings,
    warn_free_space,
)
from o3d_fluidsurf.cli.sequence import add_sequence_parser
from o3d_fluidsurf.errors import FluidSurfError, InputWarning, Interrupted, OutputBusyError

__all__ = ["main", "run", "build_parser", "DEBUG_ENV"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for documentation tools)."""
    from o3d_fluidsurf.formats.extensions import MESH_EXTENSIONS, PARTICLE_EXTENSIONS

    parser = Parser(
        prog=PROG,
        description="Smooth fluid surfaces from particles: a narrow-band SDF (OpenVDB) and optionally a mesh.",
    )
    parser.add_argument("--version", action=VersionAction)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True

    rec = sub.add_parser(
        "reconstruct",
        help="particles → OpenVDB level set (and mesh)",
        description="Reconstruct the fluid surface of a particle file.",
        epilog=f"Particle formats: {' '.join(PARTICLE_EXTENSIONS)}. Mesh formats: {' '.join(MESH_EXTENSIONS)}. "
        + EXIT_CODES,
    )
    rec.add_argument("input", metavar="INPUT", type=Path, help="particle file")
    rec.add_argument(
        "-o",
        "--output",
        metavar="OUT.vdb",
        type=Path,
        help="OpenVDB file to write (default: <INPUT stem>.vdb in the current directory)",
    )
    rec.add_argument("--mesh", metavar="OUT.ply", type=Path, help="also write a triangle mesh (.ply, .obj, ...)")
    rec.add_argument(
        "--voxel-size",
        metavar="DX",
        type=positive_float,
        help="feature cell size Δx in world units (default: about 2 particles per cell); the output spacing is Δx/2",
    )
    rec.add_argument("--threads", metavar="N", type=positive_int, help="CPU threads for the network")
    add_run_options(rec)
    rec.add_argument(
        "--attributes",
        metavar="NAME[,NAME]",
        help="per-particle attributes (e.g. velocity,density; aliases like vel work) to interpolate onto the mesh "
        "vertices (--mesh .ply/.vtk/.vtu) and to write as extra VDB grids (velocity as 'vel')",
    )
    add_domain_and_mesh_options(rec, "")
    rec.add_argument(
        "--smooth-vdb",
        action="store_true",
        help="smooth the level set itself (--smooth field, --smooth-iters N) and write it to the VDB; "
        "the mesh, if any, is taken from it",
    )
    rec.set_defaults(func=_cmd_reconstruct)
    add_sequence_parser(sub)
    warm = sub.add_parser(
        "warmup",
        help="compile every kernel into numba's on-disk cache (the set-up runs it)",
        description="Fill numba's on-disk cache so that the first reconstruction, and every fresh process "
        "of this install, loads the kernels instead of compiling them (about a minute, once per install and CPU).",
    )
    warm.add_argument("--quiet", action="store_true", help="print nothing")
    warm.add_argument(
        "--check", action="store_true", help="exit 1 if anything compiled (the cache was not ready: for tests)"
    )
    warm.set_defaults(func=_cmd_warmup)
    return parser


def _cmd_warmup(args: argparse.Namespace) -> int:
    from o3d_fluidsurf.cli.warmup import warm_up

    report = warm_up(verbose=not args.quiet)
    missed = {k: v["misses"] for k, v in report.items() if v["misses"]}
    if args.check and missed:
        print_error(f"warmup: compiled in this process: {missed}")
        return 1
    return 0


def main(argv: Sequence[str] | None = None, *, exiting: bool = False) -> int:
    """Run the command line; returns the exit status instead of exiting.

    ``exiting``: the process ends right after (what :func:`run` passes); SIGINT and
    SIGTERM are then ignored once the work is done instead of restored.
    """
    with interrupts_as_exceptions(exiting), one_line_warnings():
        return _run(argv)


def run() -> None:
    """The ``o3d-fluidsurf`` console script and ``python -m o3d_fluidsurf``: exit with :func:`main`'s status,
    through :func:`~o3d_fluidsurf.cli.safety.exit_now` (without the interpreter's ~1–2 s teardown
    where that is safe).

    After SIGINT/SIGTERM (the staged files already removed) while a sequence's pipeline
    still reconstructs a frame in a thread, the process ends at once: waiting for the
    frame, or tearing torch down under it (an abort, exit -6), is not wanted. Otherwise
    ``exit_now`` keeps the normal shutdown where something needs it (``--jobs``' pool
    releases its semaphores).
    """
    status = main(exiting=True)
    pipeline = sys.modules.get("o3d_fluidsurf.sequence.pipeline")
    interrupted = status in (128 + signal.SIGINT, 128 + signal.SIGTERM)
    exit_now(status, force=interrupted and pipeline is not None and pipeline.stages_running())


def _run(argv: Sequence[str] | None) -> int:
    debug = os.environ.get(DEBUG_ENV, "") not in ("", "0")
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except ParserExit as done:
            return done.status
        return int(args.func(args))
    except UsageError as exc:
        print_error(str(exc))
        return 2
    except (Interrupted, SystemError) as exc:
        if debug:
            raise
        signum = _interrupting_signal(exc)
        if signum is None:  # a SystemError of its own
            print_error(f"unexpected {type(exc).__name__}: {_describe(exc)} (set {DEBUG_ENV}=1 for a traceback)")
            return 1
        name = signal.Signals(signum).name
        print_error(f"{'interrupted' if signum == signal.SIGINT else 'terminated'} ({name}); no partial output left")
        return 128 + signum
    except KeyboardInterrupt:
        if debug:
            raise
        print_error("interrupted; no partial output left")
        return 130
    except (FluidSurfError, OSError) as exc:
        if debug:
            raise
        print_error(cli_words(_describe(exc)))
        if isinstance(exc, OutputBusyError):
            return EXIT_BUSY
        return EXIT_IO if is_io_error(exc) else 2
    except Exception as exc:
        if debug:
            raise
        print_error(f"unexpected {type(exc).__name__}: {_describe(exc)} (set {DEBUG_ENV}=1 for a traceback)")
        return 1


def _interrupting_signal(exc: BaseException) -> int | None:
    """The signal behind ``exc``: an Interrupted, or the SystemError a compiled call
    returns when the signal's exception was raised inside it ("returned a result with an
    exception set"), whose cause is the Interrupted."""
    seen = 0
    e: BaseException | None = exc
    while e is not None and seen < 8:
        if isinstance(e, Interrupted):
            return e.signum
        e = e.__cause__ or e.__context__
        seen += 1
    return None


def _describe(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else ""
        return f"{where}: {exc.strerror}" if where else exc.strerror
    return str(exc) or type(exc).__name__


def _default_output(input_path: Path) -> Path:
    from o3d_fluidsurf.formats.particle_files import particle_extension

    ext = particle_extension(input_path)
    name = input_path.name
    stem = name[: -len(ext)] if ext else input_path.stem
    return Path(stem + ".vdb")


def _check_outputs(input_path: Path, vdb: Path, mesh: Path | None) -> None:
    """Refuse output paths that cannot work before the (long) reconstruction runs."""
    from o3d_fluidsurf.errors import InputError
    from o3d_fluidsurf.formats.checks import remove_stale_temp_files
    from o3d_fluidsurf.formats.mesh_files import MESH_EXTENSIONS

    if vdb.suffix.lower() != ".vdb":
        raise InputError(f"output {vdb} must end in .vdb (use --mesh for a mesh file)")
    if mesh is not None and mesh.suffix.lower() not in MESH_EXTENSIONS:
        raise InputError(
            f"--mesh {mesh}: unsupported mesh extension {mesh.suffix or '(none)'!r}; "
            f"supported: {', '.join(MESH_EXTENSIONS)}"
        )
    outputs = [vdb] + ([mesh] if mesh is not None else [])
    check_output_folders(outputs)  # missing: exit 2; not writable: exit 4; both before any work
    for out in outputs:
        if out.is_dir():
            raise InputError(f"output {out} is a directory")
        if input_path.exists() and out.exists() and os.path.samefile(out, input_path):
            raise InputError(f"output {out} would overwrite the input file")
    if mesh is not None and os.path.abspath(mesh) == os.path.abspath(vdb):
        raise InputError(f"the VDB and the mesh output are the same file {vdb}")
    # what a killed run left (temporaries of dead processes only; a live run's stay)
    remove_stale_temp_files(outputs)


def _check_voxel_size(args: argparse.Namespace, positions: Any, params: Any) -> None:
    """The voxel size against the particles, in one line naming the file, before any work."""
    from o3d_fluidsurf.engine.budget import check_voxel_range
    from o3d_fluidsurf.errors import InputError, MemoryBudgetError

    n = len(positions)
    if args.voxel_size is None and n < 2:
        raise InputError(
            f"{args.input}: {n} particle{'' if n == 1 else 's'}: give --voxel-size (it is suggested from the "
            "spacing of at least 2 particles)"
        )
    if args.voxel_size is None or n == 0:
        return
    if params.particle_aabb is not None:  # the particles the reconstruction keeps
        from o3d_fluidsurf.structures.particles import crop_to_aabb

        positions, _dropped = crop_to_aabb(positions, *params.particle_aabb)
        if len(positions) == 0:
            return  # the reconstruction says it, with the box
    try:
        check_voxel_range(positions, args.voxel_size, doubling=params.doubling, name="voxel_size")
    except (InputError, MemoryBudgetError) as exc:
        raise type(exc)(f"{args.input}: {exc}") from None


def _smooth_vdb(surface: Any, args: argparse.Namespace, mesh_options: Any) -> tuple[Any, Any, str]:
    """``--smooth-vdb``: the smoothed level set (written to the VDB and meshed), the mesh
    options without a second smoothing, and the log line."""
    from o3d_fluidsurf.ops.mesh_options import MeshOptions, prepare_level_set

    iso = 0.0 if args.iso is None else args.iso
    smoothing: dict[str, Any] = {}
    surface = prepare_level_set(surface, MeshOptions(iso=iso, smooth_iters=args.smooth_iters), smoothing)
    if mesh_options is not None:  # the mesh comes from the smoothed level set
        mesh_options = dataclasses.replace(mesh_options, smooth_iters=0)
    line = (
        f"level set smoothed (field, {args.smooth_iters} iterations, VDB and mesh): "
        f"volume {100.0 * smoothing['smooth_volume_change']:+.3f} %"
    )
    return surface, mesh_options, line


def _print_written(
    args: argparse.Namespace, vdb_path: Path, surface: Any, n: int, particles: Any, params: Any, elapsed: float
) -> None:
    """The files written, then one line: particles kept, voxel size, grid, blocks, seconds."""
    print(f"wrote {vdb_path}")
    if args.mesh is not None:
        print(f"wrote {args.mesh}")
    dx = surface.stats.get("feature_voxel_size")
    dx_text = f"voxel size {dx:g}" if isinstance(dx, (int, float)) else "voxel size ?"
    if args.voxel_size is None:
        dx_text += " (suggested)"
    dropped = int(surface.stats.get("particles_dropped", 0) or 0)
    kept = n - dropped
    dropped += particles.dropped if particles is not None else 0
    dropped_text = f" ({dropped:,} outside --particle-aabb dropped)" if params.particle_aabb is not None else ""
    print(
        f"{kept:,} particles{dropped_text}, {dx_text}, grid spacing {surface.voxel_size:g}, "
        f"{len(surface.grid):,} blocks, {elapsed:.2f} s"
    )


def _cmd_reconstruct(args: argparse.Namespace) -> int:
    from o3d_fluidsurf.formats.checks import remove_stale_temp_files
    from o3d_fluidsurf.formats.particle_files import read_particles

    t0 = time.perf_counter()
    vdb_path: Path = args.output if args.output is not None else _default_output(args.input)
    params, mesh_options = parse_options(args, args.mesh is not None)
    _check_outputs(args.input, vdb_path, args.mesh)
    if args.mesh is not None:
        check_normals_format(args.mesh, mesh_options)

    from o3d_fluidsurf.errors import InputError
    from o3d_fluidsurf.formats.frame import check_attributes, write_frame
    from o3d_fluidsurf.formats.particle_files import read_particle_data

    names = [] if args.attributes is None else [n.strip() for n in args.attributes.split(",") if n.strip()]
    if args.attributes is not None and not names:
        raise InputError("--attributes: no attribute names given (e.g. --attributes velocity)")
    box = params.particle_aabb
    particles = read_particle_data(args.input, names, aabb=box) if names else None
    # A missing attribute or a mesh format without attributes fails here, before the reconstruction.
    check_attributes(particles, names, vdb_path=vdb_path, mesh_path=args.mesh)
    if particles is not None:
        positions = particles.positions
    else:  # with a particle domain, non-finite particles are dropped, not refused
        positions = read_particles(args.input, finite=box is None)
    _check_voxel_size(args, positions, params)
    warn_free_space([vdb_path] + ([args.mesh] if args.mesh is not None else []), len(positions))
    from o3d_fluidsurf.engine.reconstruct import reconstruct  # torch is imported only once there is work to do

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InputWarning)  # said once, by _check_voxel_size
        surface = reconstruct(
            positions,
            args.voxel_size,
            params=params,
            model=args.model,
            device=args.device,
            threads=args.threads,
            progress=not args.no_progress,
        )
    smooth_line = None
    if args.smooth_vdb:
        surface, mesh_options, smooth_line = _smooth_vdb(surface, args, mesh_options)
    # Both files are staged next to their targets and moved into place together at
    # the end, so a failure in meshing or writing leaves neither behind.
    write_frame(
        surface,
        vdb_path=vdb_path,
        mesh_path=args.mesh,
        particles=particles,
        attributes=names,
        mesh_options=mesh_options,
    )
    _print_written(args, vdb_path, surface, len(positions), particles, params, time.perf_counter() - t0)
    remove_stale_temp_files([vdb_path] + ([args.mesh] if args.mesh is not None else []))  # see _check_outputs
    if smooth_line is not None:
        print(smooth_line)
    report = surface.stats.get("mesh") if mesh_options is not None else None
    if isinstance(report, dict):
        from o3d_fluidsurf.ops.mesh_options import describe_report

        print(describe_report(report))
        check = report.get("check")
        if check is not None:
            print(check.line())
            if not check.ok:
                return EXIT_MESH_CHECK
    return 0
