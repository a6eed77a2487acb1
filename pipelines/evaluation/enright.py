"""Enright test (docs/method.md §10, paper Figs. 4 and 6): particles through a reversing 3-D vortex.

Volume particles (2 per cell Δx = 2h) and surface markers of a sphere (r = 0.15 at
(0.35, 0.35, 0.35)) and of a bumpy sphere are advected through Enright's velocity
field with SSP-RK3; at every evaluated frame each method reconstructs φ from the
volume particles alone and the error ``E = (1/N) Σ |φ(x_i) − c| / ‖∇φ(x_i)‖`` is
measured at the markers, ``c`` being the method's iso offset calibrated at t = 0.

    python -m pipelines.evaluation.enright --size quick --out out/eval [--methods ours,pahi]
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import InputError

from . import common as C

__all__ = ["CONFIGS", "PERIOD", "advect", "main", "rk3_step", "run", "velocity"]

#: Period T of the velocity field (the flow reverses at T/2 and undoes itself at T).
PERIOD = 3.0
#: Advection step (s): the paper's frame 150 is the turning point T/2, i.e. 100 frames/s.
FRAME_DT = 0.01

#: Run sizes: output spacing h, frames evaluated (every ``stride``-th of the 0.01 s
#: frames up to ``t_end``), marker count, sampling seed.
CONFIGS: dict[str, dict[str, Any]] = {
    "tiny": {"h": 1 / 40, "ppc": 2.0, "t_end": 0.3, "stride": 15, "markers": 300, "seed": 11, "shapes": ["sphere"]},
    "quick": {
        "h": 1 / 100,
        "ppc": 2.0,
        "t_end": 3.0,
        "stride": 75,
        "markers": 1500,
        "seed": 11,
        "shapes": ["sphere", "bumpy"],
    },
    "full": {
        "h": 1 / 200,
        "ppc": 2.0,
        "t_end": 3.0,
        "stride": 10,
        "markers": 6000,
        "seed": 11,
        "shapes": ["sphere", "bumpy"],
    },
}
SHAPE_TITLES = {"sphere": "sphere", "bumpy": "bumpy sphere"}


def velocity(x: np.ndarray, t: float) -> np.ndarray:
    """Enright's field at positions ``x`` (M, 3) and time ``t``: ``(M, 3) float64``."""
    px, py, pz = (math.pi * x[:, i] for i in range(3))
    s = math.cos(math.pi * t / PERIOD)
    u = 2.0 * np.sin(px) ** 2 * np.sin(2 * py) * np.sin(2 * pz)
    v = -np.sin(2 * px) * np.sin(py) ** 2 * np.sin(2 * pz)
    w = -np.sin(2 * px) * np.sin(2 * py) * np.sin(pz) ** 2
    return s * np.stack([u, v, w], axis=1)


def rk3_step(x: np.ndarray, t: float, dt: float) -> np.ndarray:
    """One SSP-RK3 (Shu–Osher) step of ``dx/dt = velocity(x, t)``: ``(M, 3) float64``."""
    x1 = x + dt * velocity(x, t)
    x2 = 0.75 * x + 0.25 * (x1 + dt * velocity(x1, t + dt))
    return x / 3.0 + 2.0 / 3.0 * (x2 + dt * velocity(x2, t + 0.5 * dt))


def advect(points: np.ndarray, frames: Sequence[int], dt: float = FRAME_DT) -> Iterator[tuple[int, np.ndarray]]:
    """Positions at each requested frame ``n`` (time ``n·dt``), advected from frame 0.

    Yields
    ------
    (frame, positions (M, 3) float64), in increasing frame order.
    """
    wanted = sorted({int(f) for f in frames})
    if not wanted or wanted[0] < 0:
        raise InputError(f"frames must be non-negative, got {frames!r}")
    x = np.array(points, dtype=np.float64)
    n = 0
    for f in wanted:
        while n < f:
            x = rk3_step(x, n * dt, dt)
            n += 1
        yield f, x.copy()


def _shape(name: str) -> Any:
    from training.shapes import Sphere

    centre = (0.35, 0.35, 0.35)
    if name == "sphere":
        return Sphere(np.array(centre), 0.15)
    if name == "bumpy":
        return C.bumpy_sphere(centre, 0.15)
    raise InputError(f"unknown Enright shape {name!r}")


def _markers(shape: Any, n: int) -> np.ndarray:
    if isinstance(shape, C.BumpySphere):
        return shape.surface_points(n)
    return shape.center + shape.radius * C.fibonacci_sphere(n)


def frame_list(cfg: dict[str, Any]) -> list[int]:
    """Evaluated frames: every ``stride``-th frame up to ``t_end``, and T/4 and T/2 if reached."""
    last = round(cfg["t_end"] / FRAME_DT)
    frames = set(range(0, last + 1, int(cfg["stride"])))
    for mark in (round(PERIOD / 4 / FRAME_DT), round(PERIOD / 2 / FRAME_DT)):
        if mark <= last:
            frames.add(mark)
    return sorted(frames)


def _run_unit(shape_name: str, name: str, method: Any, cfg: dict[str, Any], out: Path, force: bool) -> dict[str, Any]:
    """One (shape, method) pair over all frames, cached in ``<shape>_<method>.json``."""
    unit_cfg = {**cfg, "shape": shape_name, "method": name, **C.method_identity(name)}
    path = out / f"{shape_name}_{name}.json"
    hit = C.cached(path, unit_cfg, force, out / "panels")
    if hit is not None and "topology" in hit:  # results from before the topology was measured: redo
        return hit
    h, ppc = cfg["h"], cfg["ppc"]
    dx = 2.0 * h
    shape = _shape(shape_name)
    particles = C.sample_volume(shape, dx, ppc, cfg["seed"])
    markers = _markers(shape, cfg["markers"])
    spacing = C.nominal_spacing(dx, ppc)
    n_p = len(particles)
    frames = frame_list(cfg)
    half = round(PERIOD / 2 / FRAME_DT)
    rows: list[dict[str, Any]] = []
    offset = 0.0
    e0_raw = math.nan
    panels: dict[str, str | None] = {}
    topology: dict[str, dict[str, int]] = {}
    for frame, x in advect(np.concatenate([particles, markers]), frames):
        run = C.run_method(method, x[:n_p], h, spacing)
        t = frame * FRAME_DT
        row: dict[str, Any] = {
            "frame": frame,
            "t": t,
            "E_h": math.nan,
            "capped": math.nan,
            "seconds": run.seconds,
            "error": run.error,
        }
        if run.surface is not None:
            if frame == 0:
                e0_raw = C.enright_error(run.surface, x[n_p:]) / h
                offset = C.calibrate_offset(run.surface, x[n_p:])
            d = C.distance_estimate(run.surface, x[n_p:], offset)
            row["E_h"] = float(np.mean(np.abs(d))) / h
            row["capped"] = float(np.mean(np.abs(d) >= C.DISTANCE_CAP_H * h - 1e-12))
            if frame in (0, half):
                mesh = run.surface.to_mesh(iso=offset)
                p = C.render_panel(mesh, out / "panels" / f"{shape_name}_{name}_f{frame:03d}.png", view=(20.0, -50.0))
                panels[str(frame)] = None if p is None else p.name
                topology[str(frame)] = C.mesh_topology(mesh)
        rows.append(row)
        C.print_progress(f"  enright {shape_name:6s} {name:20s} t={t:4.2f} E={row['E_h']:.3f}h", run)
    e = np.array([r["E_h"] for r in rows], dtype=np.float64)
    result = {
        "config": C.jsonable(unit_cfg),
        "particles": n_p,
        "markers": len(markers),
        "offset_h": offset / h,
        "E0_uncalibrated_h": e0_raw,
        "E_mean_h": float(np.nanmean(e)) if np.isfinite(e).any() else math.nan,
        "E_max_h": float(np.nanmax(e)) if np.isfinite(e).any() else math.nan,
        "seconds_total": float(sum(r["seconds"] for r in rows)),
        "failed_frames": int(sum(r["error"] is not None for r in rows)),
        "panels": panels,
        "topology": topology,
        "rows": rows,
    }
    C.write_json(path, result)
    return C.jsonable(result)


def _plot(summary: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shapes = list(summary["shapes"])
    fig, axes = plt.subplots(1, len(shapes), figsize=(5.2 * len(shapes), 3.8), squeeze=False)
    for ax, s in zip(axes[0], shapes):
        for name, res in summary["shapes"][s].items():
            t = [r["t"] for r in res["rows"]]
            e = [np.nan if r["E_h"] is None else r["E_h"] for r in res["rows"]]
            ax.plot(t, e, marker="o", ms=3, label=name)
        ax.set_title(f"Enright, {SHAPE_TITLES[s]}")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("E / h")
        ax.axvline(PERIOD / 2, color="0.8", lw=0.8, zorder=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return C.save_figure(fig, path, tight=True)


def run(out_dir: Path, size: str, methods: Sequence[str] | None = None, force: bool = False) -> dict[str, Any]:
    """Run (or reuse) every (shape, method) unit and write the tables, plot and pictures.

    Writes under ``out_dir/enright/``: ``<shape>_<method>.json`` (per-frame rows),
    ``enright.csv`` (all rows), ``summary.json``, ``enright_E.png`` and
    ``<shape>_meshes.png`` (meshes at t = 0 and t = T/2).

    Returns
    -------
    summary : dict, ``{"config", "shapes": {shape: {method: unit result}}}``.
    """
    exp = C.start_experiment(CONFIGS, out_dir, "enright", size, methods, force)
    cfg, out = exp.cfg, exp.out
    shapes: dict[str, dict[str, Any]] = {}
    for s in cfg["shapes"]:
        shapes[s] = {name: _run_unit(s, name, fn, cfg, out, force) for name, fn in exp.methods.items()}
    rows = [
        {"shape": s, "method": m, **{k: r[k] for k in ("frame", "t", "E_h", "capped", "seconds")}, "error": r["error"]}
        for s, per in shapes.items()
        for m, res in per.items()
        for r in res["rows"]
    ]
    C.write_csv(out / "enright.csv", rows)
    summary = {"config": cfg, "size": size, "shapes": shapes}
    _plot(summary, out / "enright_E.png")
    half = str(round(PERIOD / 2 / FRAME_DT))
    for s, per in shapes.items():
        grid = []
        labels = []
        for key, label in (("0", "t = 0"), (half, f"t = {PERIOD / 2:g} (T/2)")):
            if any(key in res["panels"] for res in per.values()):
                grid.append(
                    [
                        (m, (out / "panels" / res["panels"][key]) if res["panels"].get(key) else None)
                        for m, res in per.items()
                    ]
                )
                labels.append(label)
        if grid:
            C.compose_panels(
                grid,
                out / f"{s}_meshes.png",
                row_labels=labels,
                title=f"Enright, {SHAPE_TITLES[s]} (iso = calibrated offset)",
            )
    C.write_json(out / "summary.json", {k: v for k, v in summary.items()})
    return summary


def main(argv: list[str] | None = None) -> int:
    status, s = C.experiment_main(run, __doc__, argv)
    for shape, per in s["shapes"].items():
        for m, res in per.items():
            print(f"{shape:6s} {m:20s} mean E = {res['E_mean_h']:.3f} h")
    return status


if __name__ == "__main__":
    sys.exit(main())
