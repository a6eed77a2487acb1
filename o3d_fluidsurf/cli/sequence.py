"""``o3d-fluidsurf sequence``: every frame of a pattern, through :func:`o3d_fluidsurf.sequence.run.reconstruct_sequence`."""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import time
from pathlib import Path
from typing import Any

from o3d_fluidsurf.cli import options
from o3d_fluidsurf.cli.safety import cli_words, is_io_error

__all__ = ["add_sequence_parser", "cmd_sequence", "bar_postfix"]


def add_sequence_parser(sub: Any) -> None:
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
            "--jobs 2. " + options.EXIT_CODES + " A failed frame counts before a failed mesh check."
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
        type=options.positive_float,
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
    where.add_argument(
        "--jobs", metavar="N", type=options.positive_int, default=1, help="worker processes on this machine"
    )
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run the frames on this Dask scheduler")
    where.add_argument(
        "--dask-local", metavar="N", type=options.positive_int, help="run them on a local Dask cluster of N workers"
    )
    seq.add_argument(
        "--threads", metavar="N", type=options.positive_int, help="torch threads per frame (default: cores / workers)"
    )
    options.add_run_options(seq)
    seq.add_argument(
        "--no-pipeline",
        action="store_true",
        help="in this process (no --jobs): read, reconstruct and write each frame one after the other, instead of "
        "reading frame i+1 and writing frame i-1 while frame i reconstructs (the same files; slower)",
    )
    options.add_domain_and_mesh_options(seq, " (the same box for every frame)")
    seq.set_defaults(func=cmd_sequence)


def cmd_sequence(args: argparse.Namespace) -> int:
    from o3d_fluidsurf.errors import InputError
    from o3d_fluidsurf.formats.extensions import MESH_EXTENSIONS
    from o3d_fluidsurf.sequence.frames import expand_pattern
    from o3d_fluidsurf.sequence.run import reconstruct_sequence

    t0 = time.perf_counter()
    params, mesh_options = options.parse_options(args, args.mesh is not None)
    if not args.output.lower().endswith(".vdb"):
        raise InputError(f"output pattern {args.output} must end in .vdb (use --mesh for meshes)")
    if args.mesh is not None and Path(args.mesh).suffix.lower() not in MESH_EXTENSIONS:
        raise InputError(
            f"--mesh {args.mesh}: unsupported mesh extension {Path(args.mesh).suffix or '(none)'!r}; "
            f"supported: {', '.join(MESH_EXTENSIONS)}"
        )
    if args.mesh is not None:
        options.check_normals_format(args.mesh, mesh_options)
    frames = expand_pattern(args.input, args.start, args.end)
    report = _Report(frames, args, boxed=params.particle_aabb is not None)
    results = reconstruct_sequence(
        frames,
        args.voxel_size,
        params=params,
        model=args.model,
        jobs=args.jobs,
        scheduler=args.scheduler,
        dask_local=args.dask_local,
        threads=args.threads,
        device=args.device,
        vdb=args.output,
        mesh=args.mesh,
        attributes=tuple(args.attributes),
        skip_existing=not args.force,
        keep_surfaces=False,
        mesh_options=mesh_options,
        on_start=report.started,
        pipelined=not args.no_pipeline,
    )
    # closing(): an interrupt in this loop must stop the workers now, not at garbage collection
    with contextlib.closing(results), report.bar:
        for r in results:
            report.frame(r)
    report.summary(time.perf_counter() - t0, mesh_options is not None and mesh_options.check)
    if report.io_failed:
        return options.EXIT_IO  # a rerun redoes the frames whose outputs could not be written
    if report.counts["failed"]:
        return 1
    return options.EXIT_MESH_CHECK if report.checks_failed else 0


class _Report:
    """The sequence's lines on stdout (one per frame, the plan, the summary) and its progress bar."""

    def __init__(self, frames: list[Any], args: argparse.Namespace, *, boxed: bool) -> None:
        from tqdm.auto import tqdm

        self.frames = frames
        self.force = bool(args.force)
        self.boxed = boxed
        self.counts = {"done": 0, "skipped": 0, "failed": 0}
        self.checks_failed = 0
        self.io_failed = 0  # frames whose outputs could not be written (exit 4)
        self.started_at = time.perf_counter()  # when the frames began (reset by on_start)
        self.removed_temps = 0
        self.dx: float | None = args.voxel_size  # the run's Δx, once known
        self.bar = tqdm(
            total=len(frames),
            desc="frames",
            unit="frame",
            disable=args.no_progress,
            file=sys.stderr,
            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}{postfix}]",
        )

    def log(self, line: str) -> None:
        self.bar.write(line, file=sys.stdout)
        sys.stdout.flush()

    def started(self, run: Any) -> None:
        """``on_start``: what the run will do (a :class:`~o3d_fluidsurf.sequence.frames.SequenceStart`)."""
        frames = self.frames
        span = f"frames {frames[0].label}–{frames[-1].label}" if len(frames) > 1 else f"frame {frames[0].label}"
        kept = "--force: redoing every frame" if self.force else f"{len(frames) - run.todo} with complete outputs"
        self.started_at = time.perf_counter()
        self.log(f"{len(frames)} frames ({span}): {run.todo} to reconstruct, {kept}")
        self.removed_temps = len(run.removed_temps)
        if run.removed_temps:
            self.log(f"removed {len(run.removed_temps)} stale temporary file(s) of an interrupted run")
        if run.voxel_size is not None:
            self.dx = run.voxel_size
            src = run.voxel_size_from
            how = f"suggested from frame {src.label}, {src.describe()}" if src is not None else "given"
            self.log(f"voxel size {run.voxel_size:.6g} for every frame ({how})")
        if run.executor is not None:
            self.log(f"running {run.executor}")
        for warning in run.warnings:
            sys.stderr.write(f"{options.PROG}: warning: {warning}\n")
        self.bar.set_postfix_str(bar_postfix(self.counts, 0.0), refresh=False)

    def frame(self, r: Any) -> None:
        """One frame's result: its line, its mesh report, the bar."""
        self.counts[r.status] += 1
        if r.status == "done":
            n = r.particles or 0
            dropped = f" ({r.particles_dropped:,} outside --particle-aabb dropped)" if self.boxed else ""
            self.log(f"frame {r.label}: {n:,} particles{dropped}, {r.seconds:.2f} s → {', '.join(map(str, r.outputs))}")
            report = getattr(r, "mesh", None)
            if isinstance(report, dict):
                from o3d_fluidsurf.ops.mesh_options import describe_report

                self.log(f"frame {r.label}: {describe_report(report)}")
                check = report.get("check")
                if check is not None:
                    self.log(f"frame {r.label}: {check.line()}")
                    self.checks_failed += not check.ok
        elif r.status == "skipped":
            self.log(f"frame {r.label}: skipped, outputs exist ({', '.join(map(str, r.outputs))})")
            _warn_voxel_size(r, self.dx)
        else:
            self.log(f"frame {r.label}: FAILED ({r.source}; skipped, reason on stderr)")
            self.bar.clear()
            self.io_failed += r.error is not None and is_io_error(r.error)
            options.print_error(f"frame {r.label}: {cli_words(r.message)}")
        self.bar.set_postfix_str(bar_postfix(self.counts, time.perf_counter() - self.started_at), refresh=False)
        self.bar.update(1)

    def summary(self, seconds: float, checked: bool) -> None:
        c = self.counts
        removed = f"; removed {self.removed_temps} stale temporary files" if self.removed_temps else ""
        self.log(
            f"summary: {len(self.frames)} frames: {c['done']} done, {c['skipped']} skipped (outputs existed), "
            f"{c['failed']} failed{removed}; {seconds:.1f} s total"
            + (f"; {self.checks_failed} meshes failed --check-mesh" if checked else "")
        )


def bar_postfix(counts: dict[str, int], wall_seconds: float) -> str:
    """The progress bar's tail: frames done, skipped, failed, and the frames reconstructed
    per second of wall time since the run began its frames (pipelined frames overlap, so
    this is the throughput, not one frame's time)."""
    per = f"{counts['done'] / wall_seconds:.2f} frames/s" if counts["done"] and wall_seconds > 0 else "- frames/s"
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
                    f"{options.PROG}: warning: frame {result.label}: {out} has voxel size {old:.6g}, this run uses {dx:.6g} "
                    "(--force redoes it)\n"
                )
