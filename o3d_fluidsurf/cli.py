"""Command line: ``o3d-fluidsurf reconstruct INPUT [-o OUT.vdb] [--mesh OUT.ply]`` and
``o3d-fluidsurf sequence 'frames/fluid_{}.bgeo' -o 'out/surface_{}.vdb' [...]``.

Exit codes: 0 success (``sequence``: every frame done or skipped), 1 some frames of a
sequence failed (each named on stderr, the others written), 2 bad input or usage (one ``o3d-fluidsurf: error: ...`` line on
stderr, no output file left behind), 3 ``--check-mesh`` found a mesh not closed,
not manifold, not consistently oriented or self-intersecting (the files are written),
1 unexpected failure (also one line; set ``O3D_FLUIDSURF_DEBUG=1`` for the traceback),
130 interrupted.

Startup is kept cheap (``--help`` in well under 0.3 s): this module imports only the
standard library at the top; numpy, torch, Open3D and OpenVDB are imported inside the
commands.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import time
from collections.abc import Callable, Generator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from o3d_fluidsurf.errors import FluidSurfError

if TYPE_CHECKING:  # annotations only: the CLI imports its commands' modules when they run
    from o3d_fluidsurf.sequence.frames import FrameResult

__all__ = ["main"]

PROG = "o3d-fluidsurf"
DEBUG_ENV = "O3D_FLUIDSURF_DEBUG"
#: Exit status when --check-mesh finds a problem (the outputs are still written).
EXIT_MESH_CHECK = 3

_EXIT_CODES = (
    "Exit status: 0 success; 1 unexpected failure (or, for sequence, some frames failed); "
    "2 bad input or usage (one error line, no output written); "
    f"{EXIT_MESH_CHECK} --check-mesh found a mesh that is not closed, not manifold, not consistently "
    "oriented or self-intersecting (the outputs are written); 130 interrupted."
)


class _UsageError(Exception):
    """Raised instead of argparse's print-usage-and-exit, so main() decides the output."""


class _Exit(Exception):
    """argparse finished on its own (``--help``, ``--version``) with this status."""

    def __init__(self, status: int) -> None:
        super().__init__(status)
        self.status = status


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        # no abbreviations: "--smooth" must not silently mean "--smooth-iters"
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        raise _UsageError(f"{message} (see '{self.prog} --help')")

    def exit(self, status: int = 0, message: str | None = None) -> NoReturn:
        if message:
            sys.stderr.write(message)
        raise _Exit(status)


def _parsed(text: str, convert: Callable[[str], Any], ok: Callable[[Any], bool], expected: str) -> Any:
    """``convert(text)`` if it converts and passes ``ok``, else argparse's one-line error."""
    try:
        value = convert(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {expected}, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"must be {expected}, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    return float(_parsed(text, float, lambda v: math.isfinite(v) and v > 0.0, "a positive finite number"))


def _positive_int(text: str) -> int:
    return int(_parsed(text, int, lambda v: v >= 1, "a positive integer"))


def _finite_float(text: str) -> float:
    return float(_parsed(text, float, math.isfinite, "a finite number"))


def _count(text: str) -> int:
    return int(_parsed(text, int, lambda v: v >= 0, "an integer >= 0"))


def _add_domain_and_mesh_options(parser: argparse.ArgumentParser, what: str) -> None:
    """The particle domain and the mesh options, shared by ``reconstruct`` and ``sequence``."""
    xyz = ("X", "Y", "Z")
    dom = parser.add_argument_group("particle domain (as splashsurf's --particle-aabb-min/max)")
    dom.add_argument(
        "--particle-aabb-min",
        nargs=3,
        metavar=xyz,
        type=_finite_float,
        help="lower corner (world units) of the particle domain: particles outside it, and non-finite ones, "
        f"are dropped before anything else{what}; their number is logged. Needs --particle-aabb-max",
    )
    dom.add_argument(
        "--particle-aabb-max", nargs=3, metavar=xyz, type=_finite_float, help="upper corner of the particle domain"
    )
    mesh = parser.add_argument_group("mesh options (need --mesh)")
    mesh.add_argument(
        "--iso", metavar="OFFSET", type=_finite_float, help="the level of φ to mesh, in world units (default 0)"
    )
    mesh.add_argument(
        "--mesh-aabb-min",
        nargs=3,
        metavar=xyz,
        type=_finite_float,
        help="cut the mesh to a box (world units): triangles outside go, crossing ones are clipped at the box "
        "planes; the mesh is then open at the cut. Needs --mesh-aabb-max",
    )
    mesh.add_argument("--mesh-aabb-max", nargs=3, metavar=xyz, type=_finite_float, help="upper corner of the mesh box")
    mesh.add_argument(
        "--normals",
        action="store_true",
        help="vertex normals from the SDF's gradient ∇φ/|∇φ| (default: Open3D's face averages); "
        "written into .ply .obj .vtk .vtu",
    )
    mesh.add_argument(
        "--smooth-iters",
        metavar="N",
        type=_count,
        default=0,
        help="iterations of volume-preserving Taubin smoothing (λ=0.5, μ=-0.53); the volume change is logged",
    )
    mesh.add_argument(
        "--decimate",
        metavar="N_TRIANGLES",
        type=_positive_int,
        help="quadric decimation to at most this many triangles",
    )
    mesh.add_argument(
        "--check-mesh",
        action="store_true",
        help="check the mesh (closed, manifold, consistently oriented, self-intersections) and print one line; "
        f"a failed check gives exit status {EXIT_MESH_CHECK}",
    )


def _box(args: argparse.Namespace, name: str) -> Any:
    """The ``(lower, upper)`` box of ``--NAME-min/--NAME-max``, or None; checked."""
    from o3d_fluidsurf.errors import InputError
    from o3d_fluidsurf.params import check_aabb

    flag = name.replace("_", "-")
    lo, hi = getattr(args, f"{name}_min"), getattr(args, f"{name}_max")
    if lo is None and hi is None:
        return None
    if lo is None or hi is None:
        missing = f"--{flag}-min" if lo is None else f"--{flag}-max"
        raise InputError(f"--{flag}-min and --{flag}-max go together: {missing} is missing")
    return check_aabb(lo, hi, name=f"--{flag}-min/--{flag}-max")


def _options(args: argparse.Namespace, mesh_given: bool) -> tuple[Any, Any]:
    """``(ReconstructionParams, MeshOptions or None)`` from the arguments, checked before any work."""
    from o3d_fluidsurf.errors import InputError
    from o3d_fluidsurf.params import ReconstructionParams

    params = ReconstructionParams(particle_aabb=_box(args, "particle_aabb"))
    mesh_box = _box(args, "mesh_aabb")
    given = [
        flag
        for flag, on in (
            ("--iso", args.iso is not None),
            ("--mesh-aabb-min/max", mesh_box is not None),
            ("--normals", args.normals),
            ("--smooth-iters", args.smooth_iters > 0),
            ("--decimate", args.decimate is not None),
            ("--check-mesh", args.check_mesh),
        )
        if on
    ]
    if not given:
        return params, None
    if not mesh_given:
        raise InputError(f"{', '.join(given)} apply to the mesh: give --mesh too")
    from o3d_fluidsurf.formats.mesh_options import MeshOptions

    options = MeshOptions(
        iso=0.0 if args.iso is None else args.iso,
        aabb=mesh_box,
        normals=args.normals,
        smooth_iters=args.smooth_iters,
        decimate=args.decimate,
        check=args.check_mesh,
    )
    return params, options


def _check_normals_format(mesh: Any, options: Any) -> None:
    from o3d_fluidsurf.errors import InputError
    from o3d_fluidsurf.formats.extensions import NORMAL_MESH_EXTENSIONS

    if options is not None and options.normals and Path(mesh).suffix.lower() not in NORMAL_MESH_EXTENSIONS:
        raise InputError(
            f"--normals: {Path(mesh).suffix} keeps no vertex normals; use one of {', '.join(NORMAL_MESH_EXTENSIONS)}"
        )


def _version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version("o3d_fluidsurf")
    except PackageNotFoundError:  # running from a source tree
        from o3d_fluidsurf._version import __version__

        return __version__


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for documentation tools)."""
    from o3d_fluidsurf.formats.extensions import MESH_EXTENSIONS, PARTICLE_EXTENSIONS

    parser = _Parser(
        prog=PROG,
        description="Smooth fluid surfaces from particles: a narrow-band SDF (OpenVDB) and optionally a mesh.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    rec = sub.add_parser(
        "reconstruct",
        help="particles → OpenVDB level set (and mesh)",
        description="Reconstruct the fluid surface of a particle file.",
        epilog=f"Particle formats: {' '.join(PARTICLE_EXTENSIONS)}. Mesh formats: {' '.join(MESH_EXTENSIONS)}. "
        + _EXIT_CODES,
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
        type=_positive_float,
        help="feature cell size Δx in world units (default: about 2 particles per cell); the output spacing is Δx/2",
    )
    rec.add_argument("--threads", metavar="N", type=_positive_int, help="CPU threads for the network")
    rec.add_argument("--model", metavar="NAME|PATH", type=_model_arg, help=_model_help())
    rec.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="where the network runs")
    rec.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    rec.add_argument(
        "--attributes",
        metavar="NAME[,NAME]",
        help="per-particle attributes (e.g. velocity,density; aliases like vel work) to interpolate onto the mesh "
        "vertices (--mesh .ply/.vtk/.vtu) and to write as extra VDB grids (velocity as 'vel')",
    )
    _add_domain_and_mesh_options(rec, "")
    rec.set_defaults(func=_cmd_reconstruct)
    _add_sequence_parser(sub)
    return parser


def _model_arg(value: str) -> str | Path:
    """``--model``: a shipped model's name stays a str, anything else is a path (checked when read)."""
    from o3d_fluidsurf.model import registry  # standard library only: --help stays cheap

    return value if registry.is_name(value) else Path(value)


def _model_help() -> str:
    from o3d_fluidsurf.model import registry

    return (
        f"a shipped model by name: {registry.choices_text()}; or a model file's path "
        f"(default: {registry.DEFAULT}; the members are described in training/MODEL_CARD.md)"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status instead of exiting."""
    debug = os.environ.get(DEBUG_ENV, "") not in ("", "0")
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except _Exit as done:
            return done.status
        return args.func(args)
    except _UsageError as exc:
        _error(str(exc))
        return 2
    except (FluidSurfError, OSError) as exc:
        if debug:
            raise
        _error(_describe(exc))
        return 2
    except KeyboardInterrupt:
        if debug:
            raise
        _error("interrupted")
        return 130
    except Exception as exc:
        if debug:
            raise
        _error(f"unexpected {type(exc).__name__}: {_describe(exc)} (set {DEBUG_ENV}=1 for a traceback)")
        return 1


def _error(message: str) -> None:
    sys.stderr.flush()
    sys.stderr.write(f"{PROG}: error: {' '.join(message.split())}\n")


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
    from o3d_fluidsurf.formats.mesh_files import MESH_EXTENSIONS

    if vdb.suffix.lower() != ".vdb":
        raise InputError(f"output {vdb} must end in .vdb (use --mesh for a mesh file)")
    if mesh is not None and mesh.suffix.lower() not in MESH_EXTENSIONS:
        raise InputError(
            f"--mesh {mesh}: unsupported mesh extension {mesh.suffix or '(none)'!r}; "
            f"supported: {', '.join(MESH_EXTENSIONS)}"
        )
    outputs = [vdb] + ([mesh] if mesh is not None else [])
    for out in outputs:
        if not out.parent.is_dir():
            raise InputError(f"output directory {out.parent} does not exist (for {out})")
        if out.is_dir():
            raise InputError(f"output {out} is a directory")
        if input_path.exists() and out.exists() and os.path.samefile(out, input_path):
            raise InputError(f"output {out} would overwrite the input file")
    if mesh is not None and os.path.abspath(mesh) == os.path.abspath(vdb):
        raise InputError(f"the VDB and the mesh output are the same file {vdb}")


def _cmd_reconstruct(args: argparse.Namespace) -> int:
    from o3d_fluidsurf.formats.particle_files import read_particles

    t0 = time.perf_counter()
    vdb_path: Path = args.output if args.output is not None else _default_output(args.input)
    params, mesh_options = _options(args, args.mesh is not None)
    _check_outputs(args.input, vdb_path, args.mesh)
    if args.mesh is not None:
        _check_normals_format(args.mesh, mesh_options)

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
    from o3d_fluidsurf.engine.reconstruct import reconstruct  # torch is imported only once there is work to do

    surface = reconstruct(
        positions,
        args.voxel_size,
        params=params,
        model=args.model,
        device=args.device,
        threads=args.threads,
        progress=not args.no_progress,
    )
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
    elapsed = time.perf_counter() - t0

    print(f"wrote {vdb_path}")
    if args.mesh is not None:
        print(f"wrote {args.mesh}")
    dx = surface.stats.get("feature_voxel_size")
    dx_text = f"voxel size {dx:g}" if isinstance(dx, (int, float)) else "voxel size ?"
    if args.voxel_size is None:
        dx_text += " (suggested)"
    dropped = int(surface.stats.get("particles_dropped", 0) or 0)
    kept = positions.shape[0] - dropped
    dropped += particles.dropped if particles is not None else 0
    dropped_text = f" ({dropped:,} outside --particle-aabb dropped)" if params.particle_aabb is not None else ""
    print(
        f"{kept:,} particles{dropped_text}, {dx_text}, grid spacing {surface.voxel_size:g}, "
        f"{len(surface.grid):,} blocks, {elapsed:.2f} s"
    )
    report = surface.stats.get("mesh") if mesh_options is not None else None
    if isinstance(report, dict):
        from o3d_fluidsurf.formats.mesh_options import describe_report

        print(describe_report(report))
        check = report.get("check")
        if check is not None:
            print(check.line())
            if not check.ok:
                return EXIT_MESH_CHECK
    return 0


# ------------------------------------------------------------------------ sequence
def _add_sequence_parser(sub: Any) -> None:
    seq = sub.add_parser(
        "sequence",
        help="a frame sequence → one OpenVDB level set (and mesh) per frame",
        description=(
            "Reconstruct every frame matching INPUT_PATTERN with one voxel size. '{}' is the frame number as "
            "written in the file names (zero padding is kept in the outputs). Reruns skip frames whose outputs "
            "exist and are complete; every output is written atomically, so a killed run resumes where it stopped."
        ),
        epilog=(
            "Example: o3d-fluidsurf sequence 'frames/fluid_{}.bgeo' -o 'out/surface_{}.vdb' --mesh 'out/mesh_{}.ply' "
            "--jobs 2. " + _EXIT_CODES + " A failed frame counts before a failed mesh check."
        ),
    )
    seq.add_argument("input", metavar="INPUT_PATTERN", help="particle files with {} for the frame number")
    seq.add_argument("-o", "--output", metavar="OUT_{}.vdb", required=True, help="OpenVDB output pattern (with {})")
    seq.add_argument("--mesh", metavar="MESH_{}.ply", help="also write a mesh per frame (pattern with {})")
    seq.add_argument("-s", "--start", metavar="START", type=int, help="first frame number (inclusive)")
    seq.add_argument("-e", "--end", metavar="END", type=int, help="last frame number (inclusive)")
    seq.add_argument("--force", action="store_true", help="redo frames whose outputs already exist")
    seq.add_argument(
        "--voxel-size",
        metavar="DX",
        type=_positive_float,
        help="feature cell size Δx for every frame (default: suggested from the first frame, ~2 particles per cell)",
    )
    seq.add_argument(
        "--attributes",
        metavar="NAMES",
        type=lambda text: [a for a in text.split(",") if a],
        default=[],
        help="comma-separated per-particle attributes to carry onto the outputs (e.g. vel)",
    )
    where = seq.add_mutually_exclusive_group()
    where.add_argument("--jobs", metavar="N", type=_positive_int, default=1, help="worker processes on this machine")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run the frames on this Dask scheduler")
    where.add_argument(
        "--dask-local", metavar="N", type=_positive_int, help="run them on a local Dask cluster of N workers"
    )
    seq.add_argument(
        "--threads", metavar="N", type=_positive_int, help="torch threads per frame (default: cores / workers)"
    )
    seq.add_argument("--model", metavar="NAME|PATH", type=_model_arg, help=_model_help())
    seq.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="where the network runs")
    seq.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _add_domain_and_mesh_options(seq, " (the same box for every frame)")
    seq.set_defaults(func=_cmd_sequence)


def _cmd_sequence(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    import o3d_fluidsurf.sequence.executors as executors_mod
    import o3d_fluidsurf.sequence.frames as frames_mod
    import o3d_fluidsurf.sequence.run as run_mod
    from o3d_fluidsurf.errors import InputError
    from o3d_fluidsurf.formats.extensions import MESH_EXTENSIONS

    t0 = time.perf_counter()
    params, mesh_options = _options(args, args.mesh is not None)
    if not args.output.lower().endswith(".vdb"):
        raise InputError(f"output pattern {args.output} must end in .vdb (use --mesh for meshes)")
    if args.mesh is not None and Path(args.mesh).suffix.lower() not in MESH_EXTENSIONS:
        raise InputError(
            f"--mesh {args.mesh}: unsupported mesh extension {Path(args.mesh).suffix or '(none)'!r}; "
            f"supported: {', '.join(MESH_EXTENSIONS)}"
        )
    if args.mesh is not None:
        _check_normals_format(args.mesh, mesh_options)
    frames = frames_mod.expand_pattern(args.input, args.start, args.end)
    model = executors_mod._ModelRef.of(args.model)
    plan = run_mod._plan(
        frames,
        args.voxel_size,
        params=params,
        model=model,
        device=args.device,
        threads=args.threads,
        vdb=args.output,
        mesh=args.mesh,
        attributes=tuple(args.attributes),
        skip_existing=not args.force,
        keep_surfaces=False,
        mesh_options=mesh_options,
    )

    def log(line: str) -> None:
        tqdm.write(line, file=sys.stdout)
        sys.stdout.flush()

    span = f"frames {frames[0].label}–{frames[-1].label}" if len(frames) > 1 else f"frame {frames[0].label}"
    kept = "--force: redoing every frame" if args.force else f"{len(frames) - plan.todo} with complete outputs"
    log(f"{len(frames)} frames ({span}): {plan.todo} to reconstruct, {kept}")
    if plan.removed_temps:
        log(f"removed {len(plan.removed_temps)} stale temporary file(s) of an interrupted run")
    dx = args.voxel_size
    if plan.todo:
        if dx is None:
            dx, source = run_mod.sequence_voxel_size(frames, params)
            log(f"voxel size {dx:.6g} for every frame (suggested from frame {source.label}, {source.describe()})")
        else:
            log(f"voxel size {dx:.6g} for every frame (given)")
        plan = plan.with_voxel_size(dx)
    counts = {"done": 0, "skipped": 0, "failed": 0}
    checks_failed = 0
    frame_seconds = 0.0
    executor = None
    if plan.todo:
        executor = executors_mod.make_executor(
            args.jobs, scheduler=args.scheduler, dask_local=args.dask_local, threads=args.threads
        )
    if executor is not None:
        log(f"running {executor.description}")
        for warning in getattr(executor, "warnings", ()):
            sys.stderr.write(f"{PROG}: warning: {warning}\n")
    bar = tqdm(
        total=len(frames),
        desc="frames",
        unit="frame",
        disable=args.no_progress,
        file=sys.stderr,
        bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}{postfix}]",
    )
    bar.set_postfix_str(_bar_postfix(counts, frame_seconds), refresh=False)
    # without an executor every frame was decided while planning (nothing to run)
    results: Generator[FrameResult, None, None] = (
        run_mod._run(plan, executor, own=True)
        if executor is not None
        else (r for r in plan.items if isinstance(r, frames_mod.FrameResult))
    )
    # closing(): an interrupt in this loop must stop the workers now, not at garbage collection
    with contextlib.closing(results), bar:
        for r in results:
            counts[r.status] += 1
            if r.status == "done":
                frame_seconds += r.seconds
                n = r.particles or 0
                dropped = f" ({r.particles_dropped:,} outside --particle-aabb dropped)" if params.particle_aabb else ""
                log(f"frame {r.label}: {n:,} particles{dropped}, {r.seconds:.2f} s → {', '.join(map(str, r.outputs))}")
                report = getattr(r, "mesh", None)
                if isinstance(report, dict):
                    from o3d_fluidsurf.formats.mesh_options import describe_report

                    log(f"frame {r.label}: {describe_report(report)}")
                    check = report.get("check")
                    if check is not None:
                        log(f"frame {r.label}: {check.line()}")
                        checks_failed += not check.ok
            elif r.status == "skipped":
                log(f"frame {r.label}: skipped, outputs exist ({', '.join(map(str, r.outputs))})")
                _warn_voxel_size(r, dx)
            else:
                log(f"frame {r.label}: FAILED ({r.source}; skipped, reason on stderr)")
                bar.clear()
                _error(f"frame {r.label}: {r.message}")
            bar.set_postfix_str(_bar_postfix(counts, frame_seconds), refresh=False)
            bar.update(1)
    removed = f"; removed {len(plan.removed_temps)} stale temporary files" if plan.removed_temps else ""
    log(
        f"summary: {len(frames)} frames: {counts['done']} done, {counts['skipped']} skipped (outputs existed), "
        f"{counts['failed']} failed{removed}; {time.perf_counter() - t0:.1f} s total"
        + (f"; {checks_failed} meshes failed --check-mesh" if mesh_options is not None and mesh_options.check else "")
    )
    if counts["failed"]:
        return 1
    return EXIT_MESH_CHECK if checks_failed else 0


def _bar_postfix(counts: dict[str, int], frame_seconds: float) -> str:
    """The progress bar's tail: frames done, skipped, failed and the mean time per reconstructed frame."""
    per = f"{frame_seconds / counts['done']:.1f} s/frame" if counts["done"] else "- s/frame"
    failed = f", {counts['failed']} failed" if counts["failed"] else ""
    return f"{counts['done']} done, {counts['skipped']} skipped{failed}, {per}"


def _warn_voxel_size(result: Any, dx: float | None) -> None:
    """Say when a skipped frame's existing VDB was made with another Δx than this run's."""
    from o3d_fluidsurf.formats.checks import vdb_feature_voxel_size

    if dx is None:
        return
    for out in result.outputs:
        if out.suffix.lower() == ".vdb":
            old = vdb_feature_voxel_size(out)
            if old is not None and not math.isclose(old, dx, rel_tol=1e-9):
                sys.stderr.write(
                    f"{PROG}: warning: frame {result.label}: {out} has voxel size {old:.6g}, this run uses {dx:.6g} "
                    "(--force redoes it)\n"
                )
