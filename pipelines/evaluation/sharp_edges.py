"""Sharp-edged solids (paper Fig. 9, ring drop): a box and a cylinder — bulge at edges.

A box and a capped cylinder, turned by a generic rotation so that no edge lies along
the grid, are sampled at 2 particles per cell and reconstructed by every method. The
exact signed distance of each vertex of the mesh's largest piece (iso 0; other pieces
are counted) to the solid is split into vertices
near an edge (within 2Δx of two faces; Δx = 2h) and vertices on the faces: the *edge
bulge* is the mean distance at the edges minus the mean on the faces, so a method's
global offset cancels — positive means the surface swells outward at the edges,
negative that it rounds them off. A cross-section through the solid shows the zero
contours against the true outline.

    python -m pipelines.evaluation.sharp_edges --size quick --out out/eval [--methods ours]
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from o3d_fluidsurf.errors import InputError
from o3d_fluidsurf.formats.atomic import atomic_output

from . import common as C

__all__ = ["CONFIGS", "SOLIDS", "edge_bulge", "edge_mask", "main", "run", "solid"]

SOLIDS = ("box", "cylinder")
#: Width of the edge region, in cells Δx = 2h.
EDGE_WIDTH_DX = 2.0
_ROTATION = Rotation.from_euler("zyx", [23.0, 17.0, 11.0], degrees=True).as_matrix()

CONFIGS: dict[str, dict[str, Any]] = {
    "tiny": {"h": 1 / 40, "ppc": 2.0, "seed": 51},
    "quick": {"h": 1 / 80, "ppc": 2.0, "seed": 51},
    "full": {"h": 1 / 200, "ppc": 2.0, "seed": 51},
}


def solid(name: str) -> Any:
    """The test solid ``name`` (``training.shapes`` with an exact SDF), centred at (0.5, 0.5, 0.5)."""
    from training.shapes import Box, CappedCylinder

    c = np.array([0.5, 0.5, 0.5])
    if name == "box":
        return Box(c, _ROTATION, np.array([0.14, 0.10, 0.07]))
    if name == "cylinder":
        return CappedCylinder(c, _ROTATION, 0.09, 0.11)
    raise InputError(f"solid must be one of {SOLIDS}, got {name!r}")


def edge_mask(shape: Any, points: np.ndarray, width: float) -> np.ndarray:
    """Points within ``width`` of two faces of the solid (its edges and corners): ``(M,) bool``."""
    q = (np.asarray(points, dtype=np.float64) - shape.center) @ shape.rotation
    if hasattr(shape, "half_extents"):
        near = np.abs(q) > (shape.half_extents - width)
        return near.sum(axis=1) >= 2
    rho = np.hypot(q[:, 0], q[:, 1])
    return (rho > shape.radius - width) & (np.abs(q[:, 2]) > shape.half_height - width)


def edge_bulge(shape: Any, vertices: np.ndarray, h: float) -> dict[str, float]:
    """Signed distances of mesh vertices near the edges and on the faces, in units of ``h``.

    Returns
    -------
    dict: ``face_mean_h``, ``edge_mean_h``, ``bulge_h`` (edge − face), ``edge_max_h``
    (largest distance outward at an edge), ``rms_h`` (all vertices), ``edge_vertices``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) == 0:
        nan = math.nan
        return {
            "face_mean_h": nan,
            "edge_mean_h": nan,
            "bulge_h": nan,
            "edge_max_h": nan,
            "rms_h": nan,
            "edge_vertices": 0,
        }
    d = shape.sdf(v) / h
    e = edge_mask(shape, v, EDGE_WIDTH_DX * 2.0 * h)
    face = float(d[~e].mean()) if (~e).any() else math.nan
    edge = float(d[e].mean()) if e.any() else math.nan
    return {
        "face_mean_h": face,
        "edge_mean_h": edge,
        "bulge_h": edge - face,
        "edge_max_h": float(d[e].max()) if e.any() else math.nan,
        "rms_h": float(np.sqrt(np.mean(d * d))),
        "edge_vertices": int(e.sum()),
    }


def _section(
    shape: Any, n: int = 121, corner: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A cross-section plane through the centre, perpendicular to an edge.

    Parameters
    ----------
    corner : None for the whole section; a half-width (world units) for a close-up of
        the section's (+, +) corner (an edge of the box, a rim of the cylinder).

    Returns the local 2-D coordinates ``(a (n,), b (n,))`` and the world points
    ``(n, n, 3)`` of the plane, and the exact SDF there ``(n, n)``.
    """
    if hasattr(shape, "half_extents"):
        half = shape.half_extents[:2]
        axes = shape.rotation[:, 0], shape.rotation[:, 1]  # local x–y: the four edges along z
    else:
        half = np.array([shape.radius, shape.half_height])
        axes = shape.rotation[:, 0], shape.rotation[:, 2]  # local x–z: through both rims
    if corner is None:
        a = np.linspace(-1.3 * half[0], 1.3 * half[0], n)
        b = np.linspace(-1.3 * half[1], 1.3 * half[1], n)
    else:
        a = np.linspace(half[0] - corner, half[0] + corner, n)
        b = np.linspace(half[1] - corner, half[1] + corner, n)
    A, B = np.meshgrid(a, b, indexing="ij")
    pts = shape.center + A[..., None] * axes[0] + B[..., None] * axes[1]
    return a, b, pts, shape.sdf(pts.reshape(-1, 3)).reshape(n, n)


def _corner_width(h: float) -> float:
    """Half-width of the corner close-up: 4 cells Δx = 8h."""
    return 8.0 * h


def _unit(name: str, method: Any, cfg: dict[str, Any], out: Path) -> dict[str, Any]:
    h = cfg["h"]
    dx = 2.0 * h
    result: dict[str, Any] = {}
    for s in SOLIDS:
        shape = solid(s)
        particles = C.sample_volume(shape, dx, cfg["ppc"], cfg["seed"])
        run = C.run_method(method, particles, h, C.nominal_spacing(dx, cfg["ppc"]))
        r: dict[str, Any] = {
            "particles": len(particles),
            "seconds": run.seconds,
            "error": run.error,
            "panel": None,
            "section": None,
        }
        if run.surface is not None:
            mesh = run.surface.to_mesh()
            outer, r["extra_pieces"] = C.largest_component(mesh)
            r.update(edge_bulge(shape, np.asarray(outer.vertices), h))
            p = C.render_panel(mesh, out / "panels" / f"{s}_{name}.png", view=(30.0, -55.0), panel_px=280)
            r["panel"] = None if p is None else p.name
            for key, corner in (("section", None), ("corner", _corner_width(h))):
                _, _, pts, _ = _section(shape, corner=corner)
                values = run.surface.sample(pts.reshape(-1, 3)).reshape(pts.shape[:2]).astype(np.float32)
                sec = out / "panels" / f"{s}_{name}_{key}.npy"
                with atomic_output(sec) as tmp:
                    np.save(tmp, values)
                r[key] = sec.name
        C.print_progress(
            f"  sharp {s:8s} {name:20s} bulge={r.get('bulge_h', math.nan):+.3f}h face={r.get('face_mean_h', math.nan):+.3f}h",
            run,
        )
        result[s] = r
    return result


def _plot(per: dict[str, Any], path: Path, h: float) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(SOLIDS), figsize=(5.6 * len(SOLIDS), 9.4))
    for j, s in enumerate(SOLIDS):
        for row, (key, corner) in enumerate((("section", None), ("corner", _corner_width(h)))):
            ax = axes[row, j]
            a, b, _, true = _section(solid(s), corner=corner)
            ax.contour(a, b, true.T, levels=[0.0], colors="k", linewidths=2.2)
            for i, (name, res) in enumerate(per.items()):
                sec = None if res[s].get(key) is None else path.parent / "panels" / res[s][key]
                if sec is None or not sec.is_file():
                    continue
                ax.contour(a, b, np.load(sec).astype(np.float64).T, levels=[0.0], colors=[f"C{i}"], linewidths=1.1)
                ax.plot([], [], color=f"C{i}", label=name)
            ax.plot([], [], color="k", lw=2.2, label="exact")
            ax.set_aspect("equal")
            if corner is None:
                ax.set_title(f"{s}: section through the centre, zero contours", fontsize=10)
            else:
                ax.set_title(
                    f"{s}: close-up of the (+,+) {'edge' if s == 'box' else 'rim'} (grid lines: 1h)", fontsize=10
                )
                ticks = a[0] + h * np.arange(round((a[-1] - a[0]) / h) + 1)
                ax.set_xticks(ticks, minor=True)
                ax.set_yticks(b[0] + h * np.arange(round((b[-1] - b[0]) / h) + 1), minor=True)
                ax.grid(which="minor", alpha=0.25)
            ax.legend(fontsize=7, loc="lower left")
    return C.save_figure(fig, path, tight=True)


def run(out_dir: Path, size: str, methods: Sequence[str] | None = None, force: bool = False) -> dict[str, Any]:
    """Run (or reuse) both solids for every method; write ``sharp/`` tables, plot and pictures."""
    exp = C.start_experiment(CONFIGS, out_dir, "sharp", size, methods, force)
    per = C.method_units(exp, _unit, {"edge_width_dx": EDGE_WIDTH_DX, "measured_on": "largest piece"})
    keys = (
        "face_mean_h",
        "edge_mean_h",
        "bulge_h",
        "edge_max_h",
        "rms_h",
        "edge_vertices",
        "extra_pieces",
        "particles",
        "seconds",
        "error",
    )
    rows = [{"solid": s, "method": m, **{k: res[s].get(k) for k in keys}} for s in SOLIDS for m, res in per.items()]
    C.write_csv(exp.out / "sharp.csv", rows)
    _plot(per, exp.out / "sharp_sections.png", exp.cfg["h"])
    grid = [[(m, C.panel_file(exp.out, res[s].get("panel"))) for m, res in per.items()] for s in SOLIDS]
    C.compose_panels(grid, exp.out / "sharp_meshes.png", row_labels=list(SOLIDS), panel_px=280)
    return C.finish_experiment(exp, "methods", per)


def main(argv: list[str] | None = None) -> int:
    return C.experiment_main(run, __doc__, argv)[0]


if __name__ == "__main__":
    sys.exit(main())
