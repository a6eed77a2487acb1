"""Accuracy of a model on analytic shapes (the model issue's acceptance figures).

    python -m training.evaluate [--model PATH] [--seed 99] [--precision float32] [--json out.json]
    python -m training.evaluate --compare-precision [--json out.json]   # float32 vs bfloat16 table

Shapes are sampled with ``seed`` (not the training seed) at Δx = 0.02 and
reconstructed with :func:`o3d_fluidsurf.reconstruct`; the zero level set is meshed
and each mesh vertex's signed distance to the analytic surface is measured. Figures
are in units of Δx: the mean signed distance and the RMS about that mean.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import o3d_fluidsurf as fs

from . import sampling, shapes

DX = 0.02
#: The network arithmetic used by every reconstruction here (set by ``--precision``).
PRECISION = "float32"


def _surface_stats(shape: shapes.Shape, mesh) -> dict[str, float]:
    v = np.asarray(mesh.vertices)
    if len(v) == 0:
        return {"mean": float("nan"), "rms": float("nan"), "max_out": float("nan"), "vertices": 0}
    d = shape.sdf(v) / DX
    return {
        "mean": float(d.mean()),
        "rms": float(np.sqrt(((d - d.mean()) ** 2).mean())),
        "max_out": float(d.max()),
        "vertices": int(len(v)),
        "closed": bool(mesh.is_watertight()),
    }


def _reconstruct(points: np.ndarray, model, params=None):
    params = params or fs.ReconstructionParams(precision=PRECISION)
    return fs.reconstruct(points, DX, model=model, params=params)


def sphere_table(model, seed: int, ppcs=(1, 2, 4, 8), radius: float = 0.25) -> list[dict]:
    rows = []
    for ppc in ppcs:
        rng = np.random.default_rng([seed, int(ppc * 10)])
        centre = np.array([0.5, 0.5, 0.5]) + rng.random(3) * DX
        shape = shapes.Sphere(centre, radius)
        pts = sampling.sample_particles(shape, DX, ppc, rng)
        mesh = _reconstruct(pts, model).to_mesh()
        rows.append({"shape": "sphere r=0.25", "ppc": ppc, "particles": int(len(pts)), **_surface_stats(shape, mesh)})
    return rows


def other_shapes(model, seed: int) -> list[dict]:
    rng = np.random.default_rng([seed, 7])
    rot = np.eye(3)
    torus = shapes.Torus(np.array([0.5, 0.5, 0.5]) + rng.random(3) * DX, rot, 0.2, 0.07)
    cyl = shapes.CappedCylinder(np.array([0.5, 0.5, 0.5]) + rng.random(3) * DX, rot, 0.15, 0.15)
    rows = []
    for name, shape in (("torus R=0.2 r=0.07", torus), ("capped cylinder r=h=0.15", cyl)):
        pts = sampling.sample_particles(shape, DX, 2.0, rng)
        mesh = _reconstruct(pts, model).to_mesh()
        row = {"shape": name, "ppc": 2, "particles": int(len(pts)), **_surface_stats(shape, mesh)}
        if isinstance(shape, shapes.CappedCylinder):
            # near the rims: vertices within 2Δx of both the side and a cap
            v = np.asarray(mesh.vertices) - shape.center if hasattr(shape, "center") else None
            if v is not None:
                radial = np.linalg.norm(v[:, :2], axis=1)
                rim = (np.abs(radial - 0.15) < 2 * DX) & (np.abs(np.abs(v[:, 2]) - 0.15) < 2 * DX)
                row["rim_max_out"] = (
                    float((shape.sdf(np.asarray(mesh.vertices)[rim]) / DX).max()) if rim.any() else float("nan")
                )
        rows.append(row)
    return rows


def isolated(model) -> dict[str, float]:
    one = _reconstruct(np.array([[0.1, 0.2, 0.3]]), model)
    m = one.to_mesh()
    v = np.asarray(m.vertices)
    r = np.linalg.norm(v - np.array([0.1, 0.2, 0.3]), axis=1) / DX if len(v) else np.array([np.nan])

    def components(gap: float) -> int:
        pts = np.array([[0.0, 0.0, 0.0], [gap * DX, 0.0, 0.0]])
        mesh = _reconstruct(pts, model).to_mesh()
        if len(mesh.triangles) == 0:
            return 0
        labels, _, _ = mesh.cluster_connected_triangles()
        return int(len(set(np.asarray(labels).tolist())))

    return {
        "single_radius_mean": float(r.mean()),
        "single_radius_min": float(r.min()),
        "single_radius_max": float(r.max()),
        "single_closed": bool(m.is_watertight()) if len(v) else False,
        "components_1.5dx": components(1.5),
        "components_6dx": components(6.0),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="model file (default: the shipped model)")
    ap.add_argument("--seed", type=int, default=99)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="spheres at 2 and 4 ppc only")
    ap.add_argument("--precision", choices=("float32", "bfloat16"), default="float32")
    ap.add_argument(
        "--compare-precision",
        action="store_true",
        help="run everything in float32 and in bfloat16 and print the differences",
    )
    a = ap.parse_args(argv)
    model = fs.load_model(a.model)
    if a.compare_precision:
        return _compare_precision(model, a)
    global PRECISION
    PRECISION = a.precision
    res = {
        "spheres": sphere_table(model, a.seed, (2, 4) if a.quick else (1, 2, 4, 8)),
        "shapes": [] if a.quick else other_shapes(model, a.seed),
        "isolated": isolated(model),
    }
    print(f"{'shape':<28}{'ppc':>4}{'particles':>10}{'mean/Δx':>9}{'rms/Δx':>8}{'max out':>8}{'closed':>7}")
    for r in res["spheres"] + res["shapes"]:
        print(
            f"{r['shape']:<28}{r['ppc']:>4}{r['particles']:>10}{r['mean']:>9.3f}{r['rms']:>8.3f}{r['max_out']:>8.2f}{str(r.get('closed')):>7}"
            + (f"   rim max out {r['rim_max_out']:.2f}Δx" if "rim_max_out" in r else "")
        )
    print("isolated:", json.dumps(res["isolated"]))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return 0


def _compare_precision(model, a: argparse.Namespace) -> int:
    """The accuracy table in float32 and bfloat16, and the change of every figure (in Δx)."""
    global PRECISION
    runs = {}
    for prec in ("float32", "bfloat16"):
        PRECISION = prec
        ppcs = (2, 4) if a.quick else (1, 2, 4, 8)
        runs[prec] = sphere_table(model, a.seed, ppcs) + ([] if a.quick else other_shapes(model, a.seed))
        runs[prec + "_isolated"] = isolated(model)
    print(
        f"{'shape':<28}{'ppc':>4}{'mean f32':>10}{'mean bf16':>10}{'Δmean':>8}{'rms f32':>9}{'rms bf16':>9}{'Δrms':>8}"
    )
    worst = 0.0
    rows = []
    for r32, r16 in zip(runs["float32"], runs["bfloat16"]):
        dm, dr = r16["mean"] - r32["mean"], r16["rms"] - r32["rms"]
        worst = max(worst, abs(dm), abs(dr))
        rows.append(
            {
                "shape": r32["shape"],
                "ppc": r32["ppc"],
                "mean_float32": r32["mean"],
                "mean_bfloat16": r16["mean"],
                "rms_float32": r32["rms"],
                "rms_bfloat16": r16["rms"],
                "closed_bfloat16": r16.get("closed"),
            }
        )
        print(
            f"{r32['shape']:<28}{r32['ppc']:>4}{r32['mean']:>10.4f}{r16['mean']:>10.4f}{dm:>+8.4f}"
            f"{r32['rms']:>9.4f}{r16['rms']:>9.4f}{dr:>+8.4f}"
        )
    i32, i16 = runs["float32_isolated"], runs["bfloat16_isolated"]
    d_iso = i16["single_radius_mean"] - i32["single_radius_mean"]
    worst = max(worst, abs(d_iso))
    print(
        f"isolated particle radius: {i32['single_radius_mean']:.4f} → {i16['single_radius_mean']:.4f} Δx ({d_iso:+.4f});"
        f" components at 1.5Δx {i32['components_1.5dx']} → {i16['components_1.5dx']}, at 6Δx {i32['components_6dx']} → {i16['components_6dx']}"
    )
    print(f"largest change of a figure: {worst:.4f} Δx")
    if a.json:
        a.json.write_text(
            json.dumps({"rows": rows, "isolated": {"float32": i32, "bfloat16": i16}, "largest_change": worst}, indent=1)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
