"""Sampling-density sweep (paper Fig. 3): a blobby sphere at 1, 2, 4, 8 and 16 particles per cell.

The same blobby sphere (R = 0.15, lobes of ±15 %) is sampled at each density of the
cell ``Δx = 2h`` and reconstructed by every method at the same ``h``. Each mesh (iso 0)
is compared with the analytic surface at the vertices of its largest connected piece:
the signed distance ``d`` of the vertices gives the deviation (bias and RMS), and the
RMS residual of ``d`` after a least-squares fit by harmonics of degree ≤ 6 of the
direction gives the roughness; other pieces (interior bubbles, specks) are counted.

    python -m pipelines.evaluation.density_sweep --size quick --out out/eval [--methods ours]
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import common as C

__all__ = ["CONFIGS", "main", "run", "surface_errors"]

CONFIGS: dict[str, dict[str, Any]] = {
    "tiny": {"h": 1 / 40, "ppcs": [1.0, 4.0], "seed": 21, "fit_degree": 6},
    "quick": {"h": 1 / 80, "ppcs": [1.0, 2.0, 4.0, 8.0, 16.0], "seed": 21, "fit_degree": 6},
    "full": {"h": 1 / 200, "ppcs": [1.0, 2.0, 4.0, 8.0, 16.0], "seed": 21, "fit_degree": 6},
}


def surface_errors(shape: C.BumpySphere, mesh: Any, h: float, degree: int = 6) -> dict[str, float]:
    """Errors of a mesh against the analytic body, in units of ``h`` (angles in degrees).

    Distances and normals are measured on the mesh's largest connected piece (the outer
    surface); the other pieces are counted (``extra_pieces``) and the volume is that of
    the whole mesh.

    Returns
    -------
    dict with ``bias_h`` (mean signed distance of the vertices, + outside),
    ``rms_h`` (RMS distance), ``roughness_h`` (RMS residual after the smooth fit),
    ``normal_deg`` (RMS angle between mesh vertex normals and the analytic normals),
    ``volume_rel`` (mesh volume / analytic volume − 1), ``vertices`` and ``extra_pieces``.
    """
    volume_rel = float(C.mesh_volume(mesh) / shape.volume() - 1.0)
    mesh, others = C.largest_component(mesh)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if len(v) == 0:
        nan = dict.fromkeys(("bias_h", "rms_h", "roughness_h", "normal_deg", "volume_rel"), math.nan)
        return {**nan, "vertices": 0, "extra_pieces": 0}
    d = shape.sdf(v)
    u = v - shape.center
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    res = C.smooth_fit_residual(u, d, degree)
    mesh.compute_vertex_normals()
    n_mesh = np.asarray(mesh.vertex_normals, dtype=np.float64)
    eps = 1e-4 * h
    g = np.stack([(shape.sdf(v + e) - shape.sdf(v - e)) / (2 * eps) for e in np.eye(3) * eps], axis=1)
    g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)
    cos = np.clip(np.einsum("ij,ij->i", n_mesh, g), -1.0, 1.0)
    return {
        "bias_h": float(d.mean() / h),
        "rms_h": float(np.sqrt(np.mean(d * d)) / h),
        "roughness_h": float(np.sqrt(np.mean(res * res)) / h),
        "normal_deg": float(np.degrees(np.sqrt(np.mean(np.arccos(cos) ** 2)))),
        "volume_rel": volume_rel,
        "vertices": len(v),
        "extra_pieces": others,
    }


def _unit(name: str, method: Any, cfg: dict[str, Any], out: Path) -> dict[str, Any]:
    h = cfg["h"]
    dx = 2.0 * h
    shape = C.blobby_sphere()
    rows = []
    panels = {}
    for ppc in cfg["ppcs"]:
        particles = C.sample_volume(shape, dx, ppc, cfg["seed"])
        run = C.run_method(method, particles, h, C.nominal_spacing(dx, ppc))
        row: dict[str, Any] = {"ppc": ppc, "particles": len(particles), "seconds": run.seconds, "error": run.error}
        if run.surface is not None:
            mesh = run.surface.to_mesh()
            row.update(surface_errors(shape, mesh, h, cfg["fit_degree"]))
            p = C.render_panel(mesh, out / "panels" / f"{name}_ppc{ppc:g}.png", view=(25.0, -60.0), panel_px=240)
            panels[f"{ppc:g}"] = None if p is None else p.name
        rows.append(row)
        C.print_progress(
            f"  density {name:20s} ppc={ppc:4g} N={len(particles):7d} roughness={row.get('roughness_h', math.nan):.3f}h"
            f" bias={row.get('bias_h', math.nan):+.3f}h",
            run,
        )
    return {"rows": rows, "panels": panels}


def _plot(per: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13.5, 3.8))
    keys = (
        ("roughness_h", "roughness / h (RMS after smooth fit)"),
        ("rms_h", "RMS distance to analytic / h"),
        ("bias_h", "mean signed distance / h"),
    )
    for ax, (key, label) in zip(axes, keys):
        for name, res in per.items():
            x = [r["ppc"] for r in res["rows"]]
            y = [np.nan if r.get(key) is None else r[key] for r in res["rows"]]
            ax.plot(x, y, marker="o", ms=4, label=name)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("particles per cell (Δx = 2h)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[2].axhline(0.0, color="0.6", lw=0.8)
    fig.suptitle("Blobby sphere, sampling-density sweep")
    return C.save_figure(fig, path, tight=True)


def run(out_dir: Path, size: str, methods: Sequence[str] | None = None, force: bool = False) -> dict[str, Any]:
    """Run (or reuse) every method over the densities; write ``density/`` tables, plot, pictures."""
    exp = C.start_experiment(CONFIGS, out_dir, "density", size, methods, force)
    per = C.method_units(exp, _unit, {"measured_on": "largest piece"})
    rows = [{"method": m, **r} for m, res in per.items() for r in res["rows"]]
    keys = [
        "method",
        "ppc",
        "particles",
        "bias_h",
        "rms_h",
        "roughness_h",
        "normal_deg",
        "volume_rel",
        "vertices",
        "extra_pieces",
        "seconds",
        "error",
    ]
    C.write_csv(exp.out / "density.csv", [{k: r.get(k) for k in keys} for r in rows])
    _plot(per, exp.out / "density.png")
    grid = [
        [
            (
                f"{name}, {ppc:g} ppc",
                C.panel_file(exp.out, res["panels"].get(f"{ppc:g}")),
            )
            for ppc in exp.cfg["ppcs"]
        ]
        for name, res in per.items()
    ]
    C.compose_panels(grid, exp.out / "density_meshes.png", panel_px=240)
    return C.finish_experiment(exp, "methods", per)


def main(argv: list[str] | None = None) -> int:
    return C.experiment_main(run, __doc__, argv)[0]


if __name__ == "__main__":
    sys.exit(main())
