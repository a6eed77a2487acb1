"""Smoothing that never folds the mesh (issue 27): every smoothing method at 5/10/25 iterations.

Methods: ours with ``MeshOptions.smooth_method`` ``field`` (the default: mean-curvature
flow of φ on the band before marching cubes), ``taubin`` (Open3D's Taubin mesh filter)
and ``laplacian`` (the guarded Laplacian mesh filter), each on our CNN's level set; and
splashsurf's own smoothing (``pysplashsurf.reconstruction_pipeline`` with
``mesh_smoothing_weights=True``, its weighted Laplacian, and ``mesh_cleanup=True`` as it
recommends) on splashsurf's own mesh. Iteration 0 is each family's unsmoothed mesh.

Scenes and measures:

* the real SPlisHSPlasH frames shipped in ``tests/data`` (``Δx`` from
  ``suggest_voxel_size`` at 2 particles per cell, ``h = Δx/2``; splashsurf at cube size
  ``h`` and ``Δp = (Δx³/2)^⅓``, as ``real_frames``): self-intersecting triangle pairs,
  volume change against the unsmoothed mesh, roughness, the seconds smoothing adds;
* a sphere of particles (radius 0.15, ``h`` per size): the same, and the RMS distance of
  the mesh vertices to the analytic sphere;
* a one-cell thin sheet (an exact SDF, so ours only): self-intersecting pairs;
* rigid-motion jitter: the bumpy sphere of ``rigid_motion`` translated by a sub-cell step
  per frame; reference points on the analytic surface move with it, and the jitter is the
  mean over frames of the RMS frame-to-frame change of their signed distance to the mesh
  (in ``h``; a rigid reconstruction gives 0).

Self-intersecting pairs: MeshLab's per-face test (as ``--check-mesh``) selects the
faces, then Open3D's ``get_self_intersecting_triangles`` counts the pairs among them.
Roughness: the RMS angle (degrees) between the normals of the two triangles at each
edge. Time: the seconds of the smoothing itself, one thread (splashsurf: its pipeline
with minus without smoothing). ``--docs`` writes the table to
``docs/results/smoothing.md`` and the "Smoothing" section of ``docs/results.md``.

    python -m pipelines.evaluation.smoothing --size quick --out out/eval [--methods field,taubin] [--docs]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import InputError

from . import common as C
from . import rigid_motion as R
from .real_frames import PPC, frame_paths

__all__ = [
    "CONFIGS",
    "SMOOTHERS",
    "intersecting_pairs",
    "main",
    "markdown",
    "one_cell_sheet",
    "results_section",
    "roughness_deg",
    "run",
]

#: The methods compared; the first three are ``MeshOptions.smooth_method``.
SMOOTHERS: tuple[str, ...] = ("field", "taubin", "laplacian", "splashsurf")
OURS = ("field", "taubin", "laplacian")
SHIPPED_FRAMES = [
    "dam_break_frame_9_6859_particles.bgeo",
    "dam_break_frame_23_24389_particles.bgeo",
    "double_dam_break_frame_01_4732_particles.vtk",
    "double_dam_break_frame_26_4732_particles.vtk",
]
CONFIGS: dict[str, dict[str, Any]] = {
    "tiny": {"frames": ["fluid_250_particles.vtu"], "iterations": [5], "h": 1 / 40, "rigid_frames": 2},
    "quick": {"frames": SHIPPED_FRAMES, "iterations": [5, 10, 25], "h": 1 / 100, "rigid_frames": 5},
    "full": {
        "frames": SHIPPED_FRAMES
        + ["octocat_32614_particles.bgeo", "hilbert_46843_particles.bgeo", "sailors_knot_19539_particles.vtk"],
        "iterations": [5, 10, 25],
        "h": 1 / 160,
        "rigid_frames": 8,
    },
}
for _c in CONFIGS.values():
    _c.update(ppc=2.0, radius=0.15, markers=2000, seed=27)
SECTION = "## Smoothing (issue #27)"
DOC_MD = C.ROOT / "docs" / "results" / "smoothing.md"
RESULTS_MD = C.ROOT / "docs" / "results.md"


# --------------------------------------------------------------------------- measures


def _arrays(mesh: Any) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64)


def intersecting_pairs(mesh: Any) -> int:
    """Pairs of triangles of ``mesh`` that cross (not counting neighbours that share a vertex)."""
    import open3d as o3d
    import pymeshlab

    v, f = _arrays(mesh)
    if f.shape[0] == 0:
        return 0
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    picked = np.flatnonzero(ms.current_mesh().face_selection_array())
    if picked.size == 0:
        return 0
    sub = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f[picked].astype(np.int32))
    )
    return int(np.asarray(sub.get_self_intersecting_triangles()).shape[0])


def roughness_deg(mesh: Any) -> float:
    """RMS angle in degrees between the normals of the two triangles at each manifold edge."""
    v, f = _arrays(mesh)
    if f.shape[0] == 0:
        return math.nan
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    norm = np.linalg.norm(n, axis=1)
    good = norm > 0.0
    n = n / np.where(good, norm, 1.0)[:, None]
    e = np.sort(np.stack([f, np.roll(f, -1, axis=1)], axis=-1).reshape(-1, 2), axis=1)
    key = e[:, 0] * (int(f.max()) + 1) + e[:, 1]
    face = np.repeat(np.arange(f.shape[0]), 3)
    order = np.argsort(key, kind="stable")
    key, face = key[order], face[order]
    _, start, count = np.unique(key, return_index=True, return_counts=True)
    two = start[count == 2]
    a, b = face[two], face[two + 1]
    ok = good[a] & good[b]
    cos = np.clip(np.einsum("ij,ij->i", n[a[ok]], n[b[ok]]), -1.0, 1.0)
    return float(np.degrees(np.sqrt(np.mean(np.arccos(cos) ** 2)))) if ok.any() else math.nan


def _signed_distance(mesh: Any, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    d = scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32)))  # type: ignore[call-overload]
    return np.asarray(d.numpy(), dtype=np.float64)


def _measures(mesh: Any, raw_volume: float, seconds: float) -> dict[str, Any]:
    vol = C.mesh_volume(mesh)
    return {
        "pairs": intersecting_pairs(mesh),
        "volume_change": (vol - raw_volume) / raw_volume if raw_volume else math.nan,
        "roughness_deg": roughness_deg(mesh),
        "seconds": seconds,
        "triangles": len(mesh.triangles),
    }


# --------------------------------------------------------------------------- meshes


def one_cell_sheet(h: float = 0.01) -> Any:
    """A disc of radius 20h, one cell h thick, tilted off the grid axes (an exact SDF)."""
    from o3d_fluidsurf.surface import FluidSurface

    n = 60
    x = -(n // 2) * h + np.arange(n) * h
    p = np.stack(np.meshgrid(x, x, x, indexing="ij"), axis=-1) + 0.03 * h
    normal = np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0)
    phi = np.maximum(np.abs(p @ normal) - 0.5 * h, np.linalg.norm(p, axis=-1) - 20 * h)
    return FluidSurface.from_dense(phi, (-(n // 2) * h,) * 3, h, band=8 * h)


def _ours_meshes(surface: Any, smoothers: Sequence[str], iterations: Sequence[int]) -> dict[str, list[Any]]:
    """``{smoother: [(iterations, mesh, seconds of the smoothing), ...]}``; iteration 0 (the raw mesh) under each.

    ``field``: ``surface.to_mesh(options)`` and the seconds of its level-set smoothing
    (``stats["mesh"]["smooth_seconds"]``, the volume correction's meshings included);
    the mesh filters: :func:`apply_mesh_options` on a copy of the raw mesh, timed whole
    (what ``to_mesh(options)`` runs after marching cubes).
    """
    import open3d as o3d

    from o3d_fluidsurf.ops.mesh_options import MeshOptions, apply_mesh_options

    raw = surface.to_mesh()
    out: dict[str, list[Any]] = {}
    for s in smoothers:
        out[s] = [(0, raw, 0.0)]
        for n in iterations:
            options = MeshOptions(smooth_iters=n, smooth_method=s)  # type: ignore[arg-type]
            if s == "field":
                mesh = surface.to_mesh(options=options)
                seconds = float(surface.stats["mesh"]["smooth_seconds"])
            else:
                t = time.perf_counter()
                mesh = apply_mesh_options(o3d.geometry.TriangleMesh(raw), surface, options, {})
                seconds = time.perf_counter() - t
            out[s].append((n, mesh, seconds))
    return out


def _splashsurf_mesh(x: np.ndarray, h: float, dp: float, iterations: int) -> tuple[Any, float]:
    """splashsurf's pipeline mesh (its recommended clean-up, ``iterations`` weighted-Laplacian steps), seconds."""
    import open3d as o3d
    import pysplashsurf

    r = 0.5 * dp  # the settings of o3d_fluidsurf.baselines.splashsurf
    t = time.perf_counter()
    data, _ = pysplashsurf.reconstruction_pipeline(
        np.ascontiguousarray(x, dtype=np.float64),
        particle_radius=r,
        rest_density=1000.0,
        smoothing_length=2.0,
        cube_size=h / r,
        iso_surface_threshold=0.6,
        multi_threading=False,
        mesh_cleanup=True,
        mesh_smoothing_weights=True,
        mesh_smoothing_iters=int(iterations) if iterations else None,
    )
    seconds = time.perf_counter() - t
    v = np.asarray(data.mesh.vertices, dtype=np.float64)
    f = np.asarray(data.mesh.triangles, dtype=np.int32)
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f)), seconds


def _splashsurf_meshes(x: np.ndarray, h: float, dp: float, iterations: Sequence[int]) -> dict[str, list[Any]]:
    """As :func:`_ours_meshes`; the seconds are the best of three pipeline runs with minus without smoothing."""

    def best(n: int) -> tuple[Any, float]:
        runs = [_splashsurf_mesh(x, h, dp, n) for _ in range(3)]
        return runs[0][0], min(t for _, t in runs)

    raw, t0 = best(0)
    rows = [(0, raw, 0.0)]
    for n in iterations:
        mesh, t = best(n)
        rows.append((n, mesh, max(t - t0, 0.0)))
    return {"splashsurf": rows}


def _meshes(family: str, x: np.ndarray, h: float, smoothers: Sequence[str], its: Sequence[int]) -> dict[str, list[Any]]:
    """Every smoother's meshes of the particles ``x`` at output spacing ``h`` (feature cell 2h)."""
    if family == "splashsurf":
        return _splashsurf_meshes(x, h, C.nominal_spacing(2.0 * h, PPC), its)
    import o3d_fluidsurf as fs

    return _ours_meshes(fs.reconstruct(x, 2.0 * h, progress=False), smoothers, its)


# --------------------------------------------------------------------------- units


def _frames_unit(family: str, smoothers: Sequence[str], cfg: dict[str, Any]) -> dict[str, Any]:
    import o3d_fluidsurf as fs
    from o3d_fluidsurf.formats.particle_files import read_particles

    per: dict[str, list[dict[str, Any]]] = {s: [] for s in smoothers}
    for path in frame_paths(cfg["frames"]):
        x = read_particles(path)
        h = fs.suggest_voxel_size(x, PPC) / 2.0
        for s, rows in _meshes(family, x, h, smoothers, cfg["iterations"]).items():
            v0 = C.mesh_volume(rows[0][1])
            for n, mesh, secs in rows:
                per[s].append({"frame": path.name.split(".")[0], "iterations": n, **_measures(mesh, v0, secs)})
        print(f"  smoothing {family:10s} {path.name}", flush=True)
    if family == "ours" and "field" in smoothers:
        per["cli_check_mesh"] = _cli_checks(cfg)
    return per


def _cli_checks(cfg: dict[str, Any]) -> list[dict[str, Any]]:
    """``o3d-fluidsurf reconstruct FRAME --mesh M.ply --smooth-iters 10 --check-mesh``: the exit status per frame."""
    import contextlib
    import io
    import tempfile

    from o3d_fluidsurf.cli import main

    rows = []
    for path in frame_paths(cfg["frames"]):
        with tempfile.TemporaryDirectory() as tmp:
            args = ["reconstruct", str(path), "-o", f"{tmp}/s.vdb", "--mesh", f"{tmp}/m.ply", "--no-progress"]
            buf = io.StringIO()
            with contextlib.redirect_stdout(buf):
                status = main([*args, "--smooth-iters", "10", "--check-mesh"])
        check = [ln for ln in buf.getvalue().splitlines() if ln.startswith("mesh check")]
        rows.append({"frame": path.name.split(".")[0], "exit": status, "line": check[0] if check else ""})
    return rows


def _sphere_unit(family: str, smoothers: Sequence[str], cfg: dict[str, Any]) -> dict[str, Any]:
    from training.shapes import Sphere

    h, c = cfg["h"], np.array([0.5, 0.5, 0.5])
    shape = Sphere(c, cfg["radius"])
    x = C.sample_volume(shape, 2.0 * h, cfg["ppc"], cfg["seed"])
    per: dict[str, list[dict[str, Any]]] = {}
    for s, rows in _meshes(family, x, h, smoothers, cfg["iterations"]).items():
        v0 = C.mesh_volume(rows[0][1])
        per[s] = []
        for n, mesh, secs in rows:
            r = np.linalg.norm(np.asarray(mesh.vertices) - c, axis=1) - cfg["radius"]
            rms = float(np.sqrt(np.mean(r * r)) / h)
            per[s].append({"iterations": n, "rms_h": rms, **_measures(mesh, v0, secs)})
    if family == "ours":
        sheet = one_cell_sheet()
        for s, rows in _ours_meshes(sheet, smoothers, cfg["iterations"]).items():
            for row, (_, mesh, _) in zip(per[s], rows):
                row["sheet_pairs"] = intersecting_pairs(mesh)
    return per


def _rigid_unit(family: str, smoothers: Sequence[str], cfg: dict[str, Any]) -> dict[str, Any]:
    h = cfg["h"]
    shape = C.bumpy_sphere((0.5, 0.5, 0.5), cfg["radius"])
    x0 = C.sample_volume(shape, 2.0 * h, cfg["ppc"], cfg["seed"])
    ref0 = shape.surface_points(cfg["markers"])
    dist: dict[tuple[str, int], list[np.ndarray]] = {}
    for k in range(cfg["rigid_frames"]):
        rot, t = R.motion("translate", k, 2.0 * h)
        x = shape.center + (x0 - shape.center) @ rot.T + t
        ref = shape.center + (ref0 - shape.center) @ rot.T + t
        for s, rows in _meshes(family, x, h, smoothers, cfg["iterations"]).items():
            for n, mesh, _ in rows:
                dist.setdefault((s, n), []).append(_signed_distance(mesh, ref))
    per: dict[str, list[dict[str, Any]]] = {}
    for (s, n), ds in dist.items():
        ch = [float(np.sqrt(np.mean((b - a) ** 2)) / h) for a, b in zip(ds, ds[1:])]
        per.setdefault(s, []).append({"iterations": n, "jitter_h": float(np.mean(ch)) if ch else math.nan})
    return per


UNITS: dict[str, Callable[[str, Sequence[str], dict[str, Any]], dict[str, Any]]] = {
    "frames": _frames_unit,
    "sphere": _sphere_unit,
    "rigid": _rigid_unit,
}


def run(out_dir: Path, size: str, methods: Sequence[str] | None = None, force: bool = False) -> dict[str, Any]:
    """Every selected smoother on every scene; the summary (also ``<out>/smoothing/summary.json``)."""
    smoothers = list(SMOOTHERS) if methods is None else list(methods)
    unknown = [m for m in smoothers if m not in SMOOTHERS]
    if unknown:
        raise InputError(f"unknown smoothing methods {unknown}; known: {list(SMOOTHERS)}")
    exp = C.start_experiment(CONFIGS, out_dir, "smoothing", size, ["ours"], force)
    families = {"ours": [s for s in smoothers if s in OURS], "splashsurf": [s for s in smoothers if s == "splashsurf"]}
    results: dict[str, dict[str, Any]] = {}
    for scene, compute in UNITS.items():
        results[scene] = {}
        for family, members in families.items():
            if not members:
                continue
            identity = C.method_identity("ours") if family == "ours" else {}
            config = {**exp.cfg, "scene": scene, "smoothers": members, **identity}
            path = exp.out / f"{scene}_{family}.json"
            res = C.unit(path, config, force, lambda: compute(family, members, exp.cfg))  # noqa: B023
            results[scene].update({k: v for k, v in res.items() if k != "config"})
    results["machine"] = C.machine_info()
    return C.finish_experiment(exp, "results", results)


# --------------------------------------------------------------------------- the table


def _pct(v: Any, digits: int = 2) -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{100.0 * v:+.{digits}f} %"


def _num(v: Any, fmt: str = ".3f") -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def _at(rows: Sequence[dict[str, Any]], n: int) -> list[dict[str, Any]]:
    return [r for r in rows if r["iterations"] == n]


def _table_rows(res: dict[str, Any], iterations: Sequence[int]) -> list[str]:
    lines = []
    for s in SMOOTHERS:
        if s not in res["frames"]:
            continue
        fr, sp, rg = res["frames"][s], res["sphere"][s], res["rigid"][s]
        for n in [0, *iterations]:
            f, (p,), (j,) = _at(fr, n), _at(sp, n), _at(rg, n)
            worst = max((r["volume_change"] for r in f), key=abs)
            name = ("ours, unsmoothed" if s in OURS else "splashsurf, unsmoothed") if n == 0 else s
            if n == 0 and s not in ("field", "splashsurf"):
                continue
            cells = [
                name,
                str(n),
                f"{sum(r['pairs'] for r in f):,}",
                _pct(worst) if n else "—",
                _num(float(np.mean([r["roughness_deg"] for r in f])), ".2f"),
                f"{p['pairs']:,}",
                _pct(p["volume_change"]) if n else "—",
                _num(p["rms_h"]),
                _num(p["roughness_deg"], ".2f"),
                f"{p['sheet_pairs']:,}" if "sheet_pairs" in p else "—",
                _num(j["jitter_h"], ".4f"),
                _num(sum(r["seconds"] for r in f), ".2f") if n else "—",
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def _acceptance(res: dict[str, Any], iterations: Sequence[int]) -> list[str]:
    fr, sp = res["frames"].get("field"), res["sphere"].get("field")
    if fr is None or sp is None:
        return []
    pairs = [r["pairs"] for r in fr if r["iterations"] > 0]
    sheet = [r.get("sheet_pairs", 0) for r in sp if r["iterations"] > 0]
    v10 = [abs(r["volume_change"]) for r in _at(fr, 10)]
    rms0 = _at(sp, 0)[0]["rms_h"]
    rms = [r["rms_h"] for r in sp if r["iterations"] > 0]
    cli = res["frames"].get("cli_check_mesh", [])

    def verdict(ok: bool) -> str:
        return "**met**" if ok else "**not met**"

    its = "/".join(str(n) for n in iterations)
    out = [
        f"- 0 self-intersecting pairs with the default (`field`) at {its} iterations on every frame "
        f"({sum(pairs)} in all) and on the one-cell sheet ({sum(sheet)}): {verdict(sum(pairs) + sum(sheet) == 0)}",
    ]
    if v10:
        out.append(
            f"- volume change at 10 iterations ≤ 1 %: worst frame {100 * max(v10):.3f} %: {verdict(max(v10) <= 0.01)}"
        )
    out.append(
        f"- sphere RMS no worse than unsmoothed ({rms0:.3f} h): {', '.join(f'{v:.3f}' for v in rms)} h: "
        f"{verdict(max(rms) <= rms0 + 1e-9)}"
    )
    if cli:
        ok = all(r["exit"] == 0 for r in cli)
        out.append(f"- `--check-mesh` after `--smooth-iters 10` exits 0 on every frame ({len(cli)}): {verdict(ok)}")
    return out


def markdown(summary: dict[str, Any], command: str) -> str:
    """The section body: the table, the per-frame pairs of the default, the acceptance lines."""
    res, cfg = summary["results"], summary["config"]
    its = cfg["iterations"]
    m = res["machine"]
    head = [
        f"Produced by `{command}` ({summary['size']} size; {m['cpu']}, one thread, {m['date']}). "
        f"Frames: {', '.join(f.split('.')[0] for f in cfg['frames'])} (`tests/data`). "
        f"Sphere: particles of a ball of radius {cfg['radius']} at h = {cfg['h']:.4g} (Δx = 2h, {cfg['ppc']:g} ppc); "
        "RMS is the vertices' distance to the analytic sphere. Jitter: the bumpy sphere translated by "
        f"a sub-cell step per frame ({cfg['rigid_frames']} frames). Volume change: against the same "
        "family's unsmoothed mesh (frames: the worst frame). Roughness: RMS angle between adjacent "
        "triangles' normals. Time: seconds of the smoothing, summed over the frames (splashsurf: its "
        "pipeline with minus without smoothing, best of 3, which is near its run-to-run noise). "
        "splashsurf's rows start from its own mesh (its RMS includes its offset from the analytic "
        "sphere), ours from our CNN's. See the docstring of `pipelines/evaluation/smoothing.py`.",
        "",
        "| method | iterations | frames: self-intersecting pairs | frames: volume change | frames: roughness (°) "
        "| sphere: pairs | sphere: volume change | sphere: RMS (h) | sphere: roughness (°) "
        "| one-cell sheet: pairs | rigid-motion jitter (h) | time (s) |",
        "|---|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|",
    ]
    lines = head + _table_rows(res, its)
    field = res["frames"].get("field")
    if field:
        lines += ["", "The default (`field`) frame by frame: self-intersecting pairs / volume change.", ""]
        frames = list(dict.fromkeys(r["frame"] for r in field))
        lines.append("| frame | " + " | ".join(f"{n} iterations" for n in its) + " |")
        lines.append("|---|" + "--:|" * len(its))
        for fname in frames:
            cells = [
                f"{r['pairs']} / {_pct(r['volume_change'], 3)}"
                for n in its
                for r in _at(field, n)
                if r["frame"] == fname
            ]
            lines.append(f"| {fname} | " + " | ".join(cells) + " |")
    acc = _acceptance(res, its)
    if acc:
        lines += ["", "Acceptance of issue 27:", "", *acc]
    return "\n".join(lines) + "\n"


def results_section() -> str:
    """The "Smoothing" section of ``docs/results.md`` from ``docs/results/smoothing.md`` ("" if absent)."""
    if not DOC_MD.is_file():
        return ""
    return f"{SECTION}\n\n" + DOC_MD.read_text("utf-8").strip() + "\n"


def _write_docs(body: str) -> None:
    """``docs/results/smoothing.md`` and the section of ``docs/results.md`` (replaced, or appended)."""
    from o3d_fluidsurf.formats.atomic import write_atomic

    write_atomic(DOC_MD, lambda tmp: Path(tmp).write_text(body, encoding="utf-8"))
    text = RESULTS_MD.read_text("utf-8")
    section = results_section()
    if SECTION in text:
        start = text.index(SECTION)
        nxt = text.find("\n## ", start + len(SECTION))
        text = text[:start] + section + ("" if nxt < 0 else text[nxt:])
    else:
        text = text.rstrip("\n") + "\n\n" + section
    write_atomic(RESULTS_MD, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--size", choices=C.SIZES, default="quick")
    ap.add_argument("--out", type=Path, default=Path("out/eval"))
    ap.add_argument("--methods", type=lambda s: [m for m in s.split(",") if m], default=None)
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--docs", action="store_true", help="write docs/results/smoothing.md and its results.md section")
    a = ap.parse_args(argv)
    C.set_single_thread()
    summary = run(a.out, a.size, a.methods, a.force)
    command = f"python -m pipelines.evaluation.smoothing --size {a.size}" + (" --docs" if a.docs else "")
    if a.methods is not None:
        command += f" --methods {','.join(a.methods)}"
    body = markdown(summary, command)
    out = a.out / "smoothing" / "smoothing.md"
    out.write_text(body, encoding="utf-8")
    print(body)
    if a.docs:
        _write_docs(body)
        print(f"wrote {DOC_MD} and the section of {RESULTS_MD}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
