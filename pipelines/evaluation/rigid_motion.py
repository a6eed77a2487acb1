"""Rigid translation and rotation of a bumpy sphere (paper Fig. 7): temporal coherence.

The particles of a bumpy sphere move rigidly (a sub-cell translation, or a rotation
about a tilted axis through the centre, per frame) and every method reconstructs each
frame. Reference points fixed on the analytic surface in the body frame are carried by
the same motion; the coherence of frame ``k`` is the RMS over those points of the change
of the distance estimate ``d = φ/‖∇φ‖`` from frame ``k − 1`` to frame ``k``, i.e. the
change of φ once the rigid motion is undone. An exactly rigid reconstruction gives 0.
The volume drift is the mesh volume relative to frame 0.

    python -m pipelines.evaluation.rigid_motion --size quick --out out/eval [--methods ours]
"""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from o3d_fluidsurf.errors import InputError
from o3d_fluidsurf.surface import FluidSurface

from . import common as C

__all__ = ["CASES", "CONFIGS", "coherence_series", "main", "motion", "run"]

#: Per-frame motions, in cells Δx = 2h (translation) and degrees (rotation): generic,
#: so that no frame lines up with the grid.
CASES: dict[str, dict[str, Any]] = {
    "translate": {"translation_dx": [0.31, 0.17, 0.07], "degrees": 0.0},
    "rotate": {"translation_dx": [0.0, 0.0, 0.0], "degrees": 3.0},
}
ROTATION_AXIS = (1.0, 2.0, 3.0)

CONFIGS: dict[str, dict[str, Any]] = {
    "tiny": {"h": 1 / 40, "ppc": 2.0, "frames": 3, "markers": 400, "seed": 31},
    "quick": {"h": 1 / 80, "ppc": 2.0, "frames": 6, "markers": 2000, "seed": 31},
    "full": {"h": 1 / 200, "ppc": 2.0, "frames": 16, "markers": 8000, "seed": 31},
}


def motion(case: str, k: int, dx: float) -> tuple[np.ndarray, np.ndarray]:
    """Rigid motion of frame ``k``: ``(rotation (3, 3), translation (3,))``, about the body centre."""
    if case not in CASES:
        raise InputError(f"case must be one of {tuple(CASES)}, got {case!r}")
    c = CASES[case]
    axis = np.asarray(ROTATION_AXIS) / np.linalg.norm(ROTATION_AXIS)
    rot = Rotation.from_rotvec(axis * math.radians(c["degrees"] * k)).as_matrix()
    return rot, k * dx * np.asarray(c["translation_dx"], dtype=np.float64)


def coherence_series(
    method: Callable[..., FluidSurface],
    particles: np.ndarray,
    reference: np.ndarray,
    centre: np.ndarray,
    motions: Sequence[tuple[np.ndarray, np.ndarray]],
    h: float,
    spacing: float,
) -> tuple[list[dict[str, Any]], FluidSurface | None]:
    """Reconstruct every rigidly moved frame and measure the change of φ on the body.

    Parameters
    ----------
    method : a registered method.
    particles : (N, 3) float64, frame-0 particles.
    reference : (M, 3) float64, frame-0 points on the analytic surface.
    centre : (3,) float64, the rotation centre.
    motions : per frame ``(R (3, 3), t (3,))``; frame ``k`` is ``x ↦ c + R (x − c) + t``.
    h, spacing : output spacing and particle spacing given to the method.

    Returns
    -------
    rows : one dict per frame: ``frame``, ``change_h`` (RMS of ``d_k − d_{k−1}`` at the
        carried reference points, in h; NaN at frame 0 or after a failure),
        ``max_change_h``, ``volume`` (mesh volume), ``seconds``, ``error``.
    last : the last frame's surface (None if it failed).
    """
    c = np.asarray(centre, dtype=np.float64)
    prev: np.ndarray | None = None
    rows = []
    surface: FluidSurface | None = None
    for k, (rot, t) in enumerate(motions):
        x = c + (particles - c) @ rot.T + t
        ref = c + (reference - c) @ rot.T + t
        run = C.run_method(method, x, h, spacing)
        row: dict[str, Any] = {
            "frame": k,
            "change_h": math.nan,
            "max_change_h": math.nan,
            "volume": math.nan,
            "seconds": run.seconds,
            "error": run.error,
        }
        d = None
        surface = run.surface
        if run.surface is not None:
            d = C.distance_estimate(run.surface, ref)
            if prev is not None:
                delta = (d - prev) / h
                row["change_h"] = float(np.sqrt(np.mean(delta * delta)))
                row["max_change_h"] = float(np.abs(delta).max())
            row["volume"] = C.mesh_volume(run.surface.to_mesh())
        prev = d
        rows.append(row)
    return rows, surface


def _unit(case: str, name: str, method: Any, cfg: dict[str, Any], out: Path) -> dict[str, Any]:
    h = cfg["h"]
    dx = 2.0 * h
    shape = C.bumpy_sphere((0.5, 0.5, 0.5), 0.15)
    particles = C.sample_volume(shape, dx, cfg["ppc"], cfg["seed"])
    reference = shape.surface_points(cfg["markers"])
    motions = [motion(case, k, dx) for k in range(cfg["frames"])]
    rows, last_surface = coherence_series(
        method, particles, reference, shape.center, motions, h, C.nominal_spacing(dx, cfg["ppc"])
    )
    v = np.array([r["volume"] for r in rows], dtype=np.float64)
    drift = (v / v[0] - 1.0) if np.isfinite(v[0]) and v[0] != 0 else np.full_like(v, np.nan)
    for r, dr in zip(rows, drift):
        r["volume_drift"] = float(dr)
    ch = np.array([r["change_h"] for r in rows[1:]], dtype=np.float64)
    fin = np.isfinite(ch)
    print(
        f"  rigid {case:9s} {name:20s} change={np.nanmean(ch) if fin.any() else math.nan:.4f}h "
        f"drift={np.nanmax(np.abs(drift)) if np.isfinite(drift).any() else math.nan:.4f}",
        flush=True,
    )
    panel = None
    if case == "rotate" and last_surface is not None:
        p = C.render_panel(last_surface.to_mesh(), out / "panels" / f"{name}_rotate_last.png", panel_px=280)
        panel = None if p is None else p.name
    return {
        "rows": rows,
        "change_mean_h": float(np.mean(ch[fin])) if fin.any() else math.nan,
        "change_max_h": float(np.nanmax([r["max_change_h"] for r in rows[1:]])) if fin.any() else math.nan,
        "drift_max_abs": float(np.nanmax(np.abs(drift))) if np.isfinite(drift).any() else math.nan,
        "particles": len(particles),
        "panel": panel,
    }


def _plot(per: dict[str, dict[str, Any]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(per)
    fig, axes = plt.subplots(2, len(cases), figsize=(5.4 * len(cases), 6.6), squeeze=False)
    for j, case in enumerate(cases):
        for name, res in per[case].items():
            f = [r["frame"] for r in res["rows"]]
            ch = [np.nan if r["change_h"] is None else r["change_h"] for r in res["rows"]]
            dr = [np.nan if r["volume_drift"] is None else 100.0 * r["volume_drift"] for r in res["rows"]]
            axes[0, j].plot(f, ch, marker="o", ms=3, label=name)
            axes[1, j].plot(f, dr, marker="o", ms=3, label=name)
        axes[0, j].set_title(f"rigid {case}: frame-to-frame change of φ/|∇φ|")
        axes[0, j].set_ylabel("RMS change / h")
        axes[0, j].set_yscale("symlog", linthresh=1e-3)
        axes[1, j].set_title(f"rigid {case}: volume drift")
        axes[1, j].set_ylabel("volume / volume(frame 0) − 1 (%)")
        for ax in axes[:, j]:
            ax.set_xlabel("frame")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    return C.save_figure(fig, path, tight=True)


def run(out_dir: Path, size: str, methods: Sequence[str] | None = None, force: bool = False) -> dict[str, Any]:
    """Run (or reuse) both cases for every method; write ``rigid/`` tables, plot and pictures."""
    exp = C.start_experiment(CONFIGS, out_dir, "rigid", size, methods, force)
    per = {
        case: C.method_units(exp, functools.partial(_unit, case), {"case": case, "motion": case_motion}, f"{case}_")
        for case, case_motion in CASES.items()
    }
    rows = [
        {
            "case": case,
            "method": m,
            **{k: r[k] for k in ("frame", "change_h", "max_change_h", "volume", "volume_drift", "seconds", "error")},
        }
        for case, pm in per.items()
        for m, res in pm.items()
        for r in res["rows"]
    ]
    C.write_csv(exp.out / "rigid.csv", rows)
    _plot(per, exp.out / "rigid.png")
    cells = [(m, C.panel_file(exp.out, res.get("panel"))) for m, res in per["rotate"].items()]
    C.compose_panels(
        [cells[i : i + 3] for i in range(0, len(cells), 3)],
        exp.out / "rigid_meshes.png",
        panel_px=280,
        title=f"bumpy sphere after {exp.cfg['frames'] - 1} rotation steps of {CASES['rotate']['degrees']:g}°",
    )
    return C.finish_experiment(exp, "cases", per)


def main(argv: list[str] | None = None) -> int:
    return C.experiment_main(run, __doc__, argv)[0]


if __name__ == "__main__":
    sys.exit(main())
