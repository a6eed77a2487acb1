"""A line and a plane of particles moving closer together (paper Figs. 8 and 11): merging.

A straight line of equally spaced particles, and a plane of uniformly random particles
(both turned away from the grid axes), contract about their centre frame by frame, the mean spacing going linearly from
``6Δx`` (isolated particles) to ``0.5Δx`` (a solid filament or sheet; ``Δx = 2h``).
Every frame, the number of 6-connected components of the nodes with ``φ < 0`` is
counted: merging is monotonic when that count never increases. On the last frame the
filament's diameter and the sheet's thickness are measured by casting rays from the
particles' axis or plane to the zero level set; their uniformity is the coefficient of
variation (standard deviation / mean) away from the ends and edges.

    python -m pipelines.evaluation.merging --size quick --out out/eval [--methods ours]
"""

from __future__ import annotations

import functools
import itertools
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from o3d_fluidsurf.errors import InputError
from o3d_fluidsurf.surface import FluidSurface

from . import common as C

__all__ = ["CASES", "CONFIGS", "line_diameter", "main", "plane_thickness", "run", "scene"]

CASES = ("line", "plane")
#: Mean spacing at the first and last frame, in cells Δx = 2h: from twice our kernel
#: radius (3Δx; no particle's features reach another's) to a solid filament or sheet.
SPACING_START_DX, SPACING_END_DX = 6.0, 0.5
#: Centre of both scenes, off the grid's symmetry by generic sub-cell amounts (× h).
_CENTRE = np.array([0.5, 0.5, 0.5])
_CENTRE_SHIFT_H = np.array([0.31, 0.23, 0.17])
#: Orientation of both scenes (columns e1, e2, e3): the line runs along e1, the plane
#: spans e1, e2. Turned away from the grid axes so that no spacing is commensurate with
#: the grid (a line along x with spacing h would sample every node identically).
_FRAME_EULER_DEG = (27.0, 19.0, 13.0)
FRAME = Rotation.from_euler("zyx", _FRAME_EULER_DEG, degrees=True).as_matrix()

CONFIGS: dict[str, dict[str, Any]] = {
    "tiny": {"h": 1 / 40, "ppc": 2.0, "frames": 4, "line_particles": 8, "plane_particles": 40, "seed": 41, "rays": 12},
    "quick": {
        "h": 1 / 80,
        "ppc": 2.0,
        "frames": 9,
        "line_particles": 16,
        "plane_particles": 150,
        "seed": 41,
        "rays": 12,
    },
    "full": {
        "h": 1 / 200,
        "ppc": 2.0,
        "frames": 34,
        "line_particles": 30,
        "plane_particles": 400,
        "seed": 41,
        "rays": 16,
    },
}


def spacings(cfg: dict[str, Any]) -> np.ndarray:
    """Mean spacing of each frame (world units): ``(frames,) float64``, decreasing linearly."""
    dx = 2.0 * cfg["h"]
    return np.linspace(SPACING_START_DX * dx, SPACING_END_DX * dx, int(cfg["frames"]))


def scene(case: str, spacing: float, cfg: dict[str, Any]) -> np.ndarray:
    """Particles of ``case`` at mean ``spacing``: ``(n, 3) float64``.

    ``line``: ``n`` particles ``spacing`` apart along the scene's axis ``e1``. ``plane``:
    ``n`` particles uniform in a square of side ``spacing·√n`` spanned by ``e1, e2`` (the
    same random unit-square pattern scaled, so frames differ only by the contraction).
    ``e1, e2, e3`` are the columns of :data:`FRAME`, turned away from the grid axes.
    """
    c = _CENTRE + _CENTRE_SHIFT_H * cfg["h"]
    if case == "line":
        n = int(cfg["line_particles"])
        x = (np.arange(n) - 0.5 * (n - 1)) * spacing
        return c + x[:, None] * FRAME[:, 0]
    if case == "plane":
        n = int(cfg["plane_particles"])
        u = np.random.default_rng(cfg["seed"]).uniform(-0.5, 0.5, (n, 2)) * (spacing * math.sqrt(n))
        return c + u @ FRAME[:, :2].T
    raise InputError(f"case must be one of {CASES}, got {case!r}")


def line_diameter(surface: FluidSurface, particles: np.ndarray, rays: int) -> dict[str, float]:
    """Diameter of the filament around a line of particles along ``FRAME[:, 0]`` (last frame).

    Stations every ``h/2`` along the line; at each, ``rays`` rays perpendicular to it give
    radii to the zero level set. The interior is the middle 60 % of the line, the ends
    the outer 20 % on either side.

    Returns
    -------
    dict: ``diameter_h`` (twice the mean interior radius, in h), ``diameter_cv`` (std /
    mean of the per-station diameters in the interior), ``end_bulge`` (largest per-station
    diameter at the ends / mean interior diameter; > 1 is a bulge), ``gaps`` (fraction of
    interior stations whose axis point is outside).
    """
    h = surface.voxel_size
    c = particles.mean(axis=0)
    e1, e2, e3 = FRAME[:, 0], FRAME[:, 1], FRAME[:, 2]
    t = (particles - c) @ e1
    xs = np.arange(t.min(), t.max() + 1e-12, h / 2)
    ang = 2 * math.pi * np.arange(rays) / rays
    dirs = np.cos(ang)[:, None] * e2 + np.sin(ang)[:, None] * e3
    origins = np.repeat(c + xs[:, None] * e1, rays, axis=0)
    r = C.ray_extent(surface, origins, np.tile(dirs, (len(xs), 1)), 12.0 * h).reshape(len(xs), rays)
    diam = 2.0 * r.mean(axis=1)
    s = (xs - xs[0]) / max(xs[-1] - xs[0], 1e-300)
    mid = (s >= 0.2) & (s <= 0.8)
    ends = ~mid
    mean = float(diam[mid].mean()) if mid.any() else math.nan
    return {
        "diameter_h": mean / h,
        "diameter_cv": float(diam[mid].std() / mean) if mean > 0 else math.nan,
        "end_bulge": float(diam[ends].max() / mean) if mean > 0 and ends.any() else math.nan,
        "gaps": float(np.mean(r[mid, 0] == 0.0)) if mid.any() else math.nan,
    }


def plane_thickness(surface: FluidSurface, particles: np.ndarray) -> dict[str, float]:
    """Thickness of the sheet around a plane of particles spanned by ``FRAME[:, :2]`` (last frame).

    Rays along ``±FRAME[:, 2]`` from points every ``h/2`` in the middle 60 % of the square.

    Returns
    -------
    dict: ``thickness_h`` (mean, in h, over points inside), ``thickness_cv`` (std / mean),
    ``holes`` (fraction of points in the plane that are outside).
    """
    h = surface.voxel_size
    c = particles.mean(axis=0)
    u = (particles - c) @ FRAME[:, :2]
    lo, hi = u.min(axis=0), u.max(axis=0)
    a, b = lo + 0.2 * (hi - lo), hi - 0.2 * (hi - lo)
    gx, gy = np.meshgrid(np.arange(a[0], b[0], h / 2), np.arange(a[1], b[1], h / 2), indexing="ij")
    o = c + np.stack([gx.ravel(), gy.ravel()], axis=1) @ FRAME[:, :2].T
    n = np.tile(FRAME[:, 2], (len(o), 1))
    t = C.ray_extent(surface, o, n, 12.0 * h) + C.ray_extent(surface, o, -n, 12.0 * h)
    inside = t > 0.0
    mean = float(t[inside].mean()) if inside.any() else math.nan
    return {
        "thickness_h": mean / h,
        "thickness_cv": float(t[inside].std() / mean) if mean > 0 else math.nan,
        "holes": float(1.0 - inside.mean()),
    }


def _unit(case: str, name: str, method: Any, cfg: dict[str, Any], out: Path) -> dict[str, Any]:
    h = cfg["h"]
    spacing = C.nominal_spacing(2.0 * h, cfg["ppc"])
    s = spacings(cfg)
    mid_frame = int(np.argmin(np.abs(s - 3.0 * 2.0 * h)))  # about our kernel radius: merging under way
    rows = []
    final: dict[str, float] = {}
    panels: dict[str, str | None] = {}
    for k, sk in enumerate(s):
        x = scene(case, float(sk), cfg)
        run = C.run_method(method, x, h, spacing)
        row: dict[str, Any] = {
            "frame": k,
            "spacing_dx": float(sk / (2.0 * h)),
            "components": None,
            "seconds": run.seconds,
            "error": run.error,
        }
        if run.surface is not None:
            row["components"] = C.inside_components(run.surface)
            if k in (mid_frame, len(s) - 1):
                view = (20.0, -70.0) if case == "line" else (35.0, -60.0)
                p = C.render_panel(
                    run.surface.to_mesh(), out / "panels" / f"{case}_{name}_f{k:02d}.png", view=view, panel_px=260
                )
                panels[str(k)] = None if p is None else p.name
            if k == len(s) - 1:
                final = (
                    line_diameter(run.surface, x, cfg["rays"]) if case == "line" else plane_thickness(run.surface, x)
                )
        rows.append(row)
    comps = [r["components"] for r in rows]
    valid = [c for c in comps if c is not None]
    increases = sum(1 for a, b in itertools.pairwise(valid) if b > a)
    print(f"  merging {case:5s} {name:20s} components={comps} final={final}", flush=True)
    monotonic = increases == 0 and len(valid) == len(comps)
    return {
        "rows": rows,
        "components": comps,
        "increases": increases,
        "monotonic": monotonic,
        "final": final,
        "panels": panels,
        "mid_frame": mid_frame,
    }


def _plot(per: dict[str, dict[str, Any]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(per), figsize=(5.4 * len(per), 3.8), squeeze=False)
    for ax, (case, pm) in zip(axes[0], per.items()):
        for name, res in pm.items():
            x = [r["spacing_dx"] for r in res["rows"]]
            y = [np.nan if c is None else c for c in res["components"]]
            ax.plot(x, y, marker="o", ms=3, label=name, drawstyle="steps-mid")
        ax.invert_xaxis()
        if any(c for res in pm.values() for c in res["components"] if c):
            ax.set_yscale("log")
        ax.set_xlabel("mean particle spacing (Δx = 2h), frames run right to left")
        ax.set_ylabel("connected components of φ < 0")
        ax.set_title(f"merging {case}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return C.save_figure(fig, path, tight=True)


def run(out_dir: Path, size: str, methods: Sequence[str] | None = None, force: bool = False) -> dict[str, Any]:
    """Run (or reuse) both cases for every method; write ``merging/`` tables, plot and pictures."""
    exp = C.start_experiment(CONFIGS, out_dir, "merging", size, methods, force)
    per = {
        case: C.method_units(
            exp,
            functools.partial(_unit, case),
            {"case": case, "spacing_dx": [SPACING_START_DX, SPACING_END_DX], "frame_euler_deg": list(_FRAME_EULER_DEG)},
            prefix=f"{case}_",
        )
        for case in CASES
    }
    rows = [
        {"case": case, "method": m, **{k: r[k] for k in ("frame", "spacing_dx", "components", "seconds", "error")}}
        for case, pm in per.items()
        for m, res in pm.items()
        for r in res["rows"]
    ]
    C.write_csv(exp.out / "merging.csv", rows)
    _plot(per, exp.out / "merging.png")
    grid, labels = [], []
    for case, pm in per.items():
        any_res = next(iter(pm.values()))
        for k, when in ((any_res["mid_frame"], "merging"), (exp.cfg["frames"] - 1, "last frame")):
            grid.append([(m, C.panel_file(exp.out, res["panels"].get(str(k)))) for m, res in pm.items()])
            sp = any_res["rows"][k]["spacing_dx"]
            labels.append(f"{case}, {when} ({sp:.2f}Δx)")
    C.compose_panels(grid, exp.out / "merging_meshes.png", row_labels=labels, panel_px=260)
    return C.finish_experiment(exp, "cases", per)


def main(argv: list[str] | None = None) -> int:
    return C.experiment_main(run, __doc__, argv)[0]


if __name__ == "__main__":
    sys.exit(main())
