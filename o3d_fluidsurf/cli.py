"""Command line: ``o3d-fluidsurf reconstruct INPUT [-o OUT.vdb] [--mesh OUT.ply]``.

Exit codes: 0 success, 2 bad input or usage (one ``o3d-fluidsurf: error: ...`` line on
stderr, no output file left behind), 1 unexpected failure (also one line; set
``O3D_FLUIDSURF_DEBUG=1`` for the traceback), 130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import time
from pathlib import Path
from typing import NoReturn, Sequence

from .errors import FluidSurfError

__all__ = ["main"]

PROG = "o3d-fluidsurf"
DEBUG_ENV = "O3D_FLUIDSURF_DEBUG"


class _UsageError(Exception):
    """Raised instead of argparse's print-usage-and-exit, so main() decides the output."""


class _Exit(Exception):
    """argparse finished on its own (``--help``, ``--version``) with this status."""

    def __init__(self, status: int) -> None:
        super().__init__(status)
        self.status = status


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise _UsageError(f"{message} (see '{self.prog} --help')")

    def exit(self, status: int = 0, message: str | None = None) -> NoReturn:
        if message:
            sys.stderr.write(message)
        raise _Exit(status)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def _version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version("o3d_fluidsurf")
    except PackageNotFoundError:  # running from a source tree
        from . import __version__

        return __version__


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for documentation tools)."""
    from .io import MESH_EXTENSIONS, PARTICLE_EXTENSIONS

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
        epilog=f"Particle formats: {' '.join(PARTICLE_EXTENSIONS)}. Mesh formats: {' '.join(MESH_EXTENSIONS)}.",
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
    rec.add_argument("--model", metavar="PATH", type=Path, help="model checkpoint (default: the shipped model)")
    rec.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="where the network runs")
    rec.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    rec.set_defaults(func=_cmd_reconstruct)
    return parser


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
    from .io import particle_extension

    ext = particle_extension(input_path)
    name = input_path.name
    stem = name[: -len(ext)] if ext else input_path.stem
    return Path(stem + ".vdb")


def _check_outputs(input_path: Path, vdb: Path, mesh: Path | None) -> None:
    """Refuse output paths that cannot work before the (long) reconstruction runs."""
    from .errors import InputError
    from .io import MESH_EXTENSIONS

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
    from .io import atomic_output, read_particles, write_mesh

    t0 = time.perf_counter()
    vdb_path: Path = args.output if args.output is not None else _default_output(args.input)
    _check_outputs(args.input, vdb_path, args.mesh)

    positions = read_particles(args.input)
    from .reconstruct import reconstruct  # torch is imported only once there is work to do

    surface = reconstruct(
        positions,
        args.voxel_size,
        model=args.model,
        device=args.device,
        threads=args.threads,
        progress=not args.no_progress,
    )
    # Both files are staged next to their targets and moved into place together at
    # the end, so a failure in meshing or writing leaves neither behind.
    with contextlib.ExitStack() as stack:
        tmp_vdb = stack.enter_context(atomic_output(vdb_path))
        surface.to_vdb(tmp_vdb)
        if args.mesh is not None:
            tmp_mesh = stack.enter_context(atomic_output(args.mesh))
            write_mesh(surface.to_mesh(), tmp_mesh)
    elapsed = time.perf_counter() - t0

    print(f"wrote {vdb_path}")
    if args.mesh is not None:
        print(f"wrote {args.mesh}")
    dx = surface.stats.get("feature_voxel_size")
    dx_text = f"voxel size {dx:g}" if isinstance(dx, (int, float)) else "voxel size ?"
    if args.voxel_size is None:
        dx_text += " (suggested)"
    print(
        f"{positions.shape[0]:,} particles, {dx_text}, grid spacing {surface.voxel_size:g}, "
        f"{len(surface.grid):,} blocks, {elapsed:.2f} s"
    )
    return 0
