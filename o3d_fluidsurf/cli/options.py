"""What the commands share: the parser class, argument types, the particle-domain and
mesh options, the exit codes and the one-line error (standard library only: ``--help`` stays cheap)."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn, get_args

from o3d_fluidsurf.errors import PROG, printable

__all__ = [
    "PROG",
    "DEBUG_ENV",
    "EXIT_BUSY",
    "EXIT_CODES",
    "EXIT_IO",
    "EXIT_MESH_CHECK",
    "Parser",
    "VersionAction",
    "parse_options",
    "print_error",
]

DEBUG_ENV = "O3D_FLUIDSURF_DEBUG"
#: Exit status when --check-mesh finds a problem (the outputs are still written).
EXIT_MESH_CHECK = 3
#: Exit status when an output could not be written (no space, quota, I/O error, a folder
#: that is not writable): distinct from bad input (2).
EXIT_IO = 4
#: Exit status when another run holds an output folder's lock.
EXIT_BUSY = 5

EXIT_CODES = (
    "Exit status: 0 success; 1 unexpected failure (or, for sequence, some frames failed); "
    "2 bad input or usage (one error line, no output written); "
    f"{EXIT_MESH_CHECK} --check-mesh found a mesh that is not closed, not manifold, not consistently "
    f"oriented or self-intersecting (the outputs are written); {EXIT_IO} an output could not be written "
    "(no space, quota, I/O error, folder not writable; for sequence, a frame's write failed): nothing partial "
    f"is left; {EXIT_BUSY} another o3d-fluidsurf sequence holds an output folder; "
    "130 interrupted (SIGINT), 143 terminated (SIGTERM), their temporaries removed."
)


class UsageError(Exception):
    """Raised instead of argparse's print-usage-and-exit, so main() decides the output."""


class ParserExit(Exception):
    """argparse finished on its own (``--help``, ``--version``) with this status."""

    def __init__(self, status: int) -> None:
        super().__init__(status)
        self.status = status


class Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        # no abbreviations: "--smooth" must not silently mean "--smooth-iters"
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see '{self.prog} --help')")

    def exit(self, status: int = 0, message: str | None = None) -> NoReturn:
        if message:
            sys.stderr.write(message)
        raise ParserExit(status)


def _parsed(text: str, convert: Callable[[str], Any], ok: Callable[[Any], bool], expected: str) -> Any:
    """``convert(text)`` if it converts and passes ``ok``, else argparse's one-line error."""
    try:
        value = convert(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {expected}, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"must be {expected}, got {text!r}")
    return value


def positive_float(text: str) -> float:
    return float(_parsed(text, float, lambda v: math.isfinite(v) and v > 0.0, "a positive finite number"))


def positive_int(text: str) -> int:
    return int(_parsed(text, int, lambda v: v >= 1, "a positive integer"))


def finite_float(text: str) -> float:
    return float(_parsed(text, float, math.isfinite, "a finite number"))


def count(text: str) -> int:
    return int(_parsed(text, int, lambda v: v >= 0, "an integer >= 0"))


def smooth_method(text: str) -> str:
    from o3d_fluidsurf._types import SmoothMethod

    choices = get_args(SmoothMethod)
    if text not in choices:
        raise argparse.ArgumentTypeError(f"must be one of {', '.join(choices)}, got {text!r}")
    return text


def add_run_options(parser: argparse.ArgumentParser) -> None:
    """``--model``, ``--device`` and ``--no-progress``: the same for ``reconstruct`` and ``sequence``."""
    parser.add_argument("--model", metavar="NAME|PATH", type=model_arg, help=model_help())
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="where the network runs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def add_domain_and_mesh_options(parser: argparse.ArgumentParser, what: str) -> None:
    """The particle domain and the mesh options, shared by ``reconstruct`` and ``sequence``."""
    xyz = ("X", "Y", "Z")
    dom = parser.add_argument_group("particle domain (as splashsurf's --particle-aabb-min/max)")
    dom.add_argument(
        "--particle-aabb-min",
        nargs=3,
        metavar=xyz,
        type=finite_float,
        help="lower corner (world units) of the particle domain: particles outside it, and non-finite ones, "
        f"are dropped before anything else{what}; their number is logged. Needs --particle-aabb-max",
    )
    dom.add_argument(
        "--particle-aabb-max", nargs=3, metavar=xyz, type=finite_float, help="upper corner of the particle domain"
    )
    mesh = parser.add_argument_group("mesh options (need --mesh)")
    mesh.add_argument(
        "--iso", metavar="OFFSET", type=finite_float, help="the level of φ to mesh, in world units (default 0)"
    )
    mesh.add_argument(
        "--mesh-aabb-min",
        nargs=3,
        metavar=xyz,
        type=finite_float,
        help="cut the mesh to a box (world units): triangles outside go, crossing ones are clipped at the box "
        "planes; the mesh is then open at the cut. Needs --mesh-aabb-max",
    )
    mesh.add_argument("--mesh-aabb-max", nargs=3, metavar=xyz, type=finite_float, help="upper corner of the mesh box")
    mesh.add_argument(
        "--normals",
        action="store_true",
        help="vertex normals from the SDF's gradient ∇φ/|∇φ| (default: Open3D's face averages); "
        "written into .ply .obj .vtk .vtu",
    )
    mesh.add_argument(
        "--smooth-iters",
        metavar="N",
        type=count,
        default=0,
        help="iterations of volume-preserving smoothing (--smooth); the volume change is logged",
    )
    mesh.add_argument(
        "--smooth",
        metavar="METHOD",
        type=smooth_method,
        help="field (default): mean-curvature flow of the SDF before meshing, never folds the mesh; "
        "taubin: Open3D's Taubin mesh filter (folds thin sheets); laplacian: a guarded Laplacian mesh filter",
    )
    mesh.add_argument(
        "--decimate",
        metavar="N_TRIANGLES",
        type=positive_int,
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


def parse_options(args: argparse.Namespace, mesh_given: bool) -> tuple[Any, Any]:
    """``(ReconstructionParams, MeshOptions or None)`` from the arguments, checked before any work."""
    from o3d_fluidsurf.errors import InputError
    from o3d_fluidsurf.params import ReconstructionParams

    smooth_vdb = getattr(args, "smooth_vdb", False)  # reconstruct only
    if smooth_vdb and (args.smooth_iters == 0 or (args.smooth or "field") != "field"):
        raise InputError("--smooth-vdb smooths the level set: it needs --smooth-iters N > 0 and --smooth field")
    params = ReconstructionParams(particle_aabb=_box(args, "particle_aabb"))
    mesh_box = _box(args, "mesh_aabb")
    given = [
        flag
        for flag, on in (
            ("--iso", args.iso is not None),
            ("--mesh-aabb-min/max", mesh_box is not None),
            ("--normals", args.normals),
            ("--smooth-iters", args.smooth_iters > 0 and not smooth_vdb),
            ("--smooth", args.smooth is not None and not smooth_vdb),
            ("--decimate", args.decimate is not None),
            ("--check-mesh", args.check_mesh),
        )
        if on
    ]
    if not given:
        return params, None
    if not mesh_given:
        raise InputError(f"{', '.join(given)} apply to the mesh: give --mesh too")
    from o3d_fluidsurf.ops.mesh_options import MeshOptions

    options = MeshOptions(
        iso=0.0 if args.iso is None else args.iso,
        aabb=mesh_box,
        normals=args.normals,
        smooth_iters=args.smooth_iters,
        smooth_method=args.smooth or "field",
        decimate=args.decimate,
        check=args.check_mesh,
    )
    return params, options


def check_normals_format(mesh: Any, options: Any) -> None:
    from o3d_fluidsurf.errors import InputError
    from o3d_fluidsurf.formats.extensions import NORMAL_MESH_EXTENSIONS

    if options is not None and options.normals and Path(mesh).suffix.lower() not in NORMAL_MESH_EXTENSIONS:
        raise InputError(
            f"--normals: {Path(mesh).suffix} keeps no vertex normals; use one of {', '.join(NORMAL_MESH_EXTENSIONS)}"
        )


class VersionAction(argparse.Action):
    """``--version``: prints ``o3d-fluidsurf VERSION`` and exits, looking the version up
    only then (the installed metadata's lookup costs 40–180 ms, measured, on every start
    when argparse's own ``version`` action formats it while the parser is built)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kwargs: Any) -> None:
        kwargs.setdefault("help", "show the version and exit")
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: Any, values: Any, option: str | None = None) -> None:
        sys.stdout.write(f"{PROG} {package_version()}\n")
        parser.exit()


def package_version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version("o3d_fluidsurf")
    except PackageNotFoundError:  # running from a source tree
        from o3d_fluidsurf._version import __version__

        return __version__


def model_arg(value: str) -> str | Path:
    """``--model``: a shipped model's name stays a str, anything else is a path (checked when read)."""
    from o3d_fluidsurf.model import registry  # standard library only: --help stays cheap

    return value if registry.is_name(value) else Path(value)


def model_help() -> str:
    from o3d_fluidsurf.model import registry

    return (
        f"a shipped model by name: {registry.choices_text()}; or a model file's path "
        f"(default: {registry.DEFAULT}; the members are described in training/MODEL_CARD.md)"
    )


def print_error(message: str) -> None:
    """One ``o3d-fluidsurf: error: ...`` line on stderr, non-printable characters escaped."""
    text = printable(" ".join(message.split()))
    sys.stderr.flush()
    sys.stderr.write(f"{PROG}: error: {text}\n")
