"""One table, one row per model (issue #16): speed, accuracy, Enright, coherence, roughness, merging.

    python -m pipelines.evaluation.report --size quick --models v1,v2-reference,path/to/model.pt
    python -m pipelines.evaluation.family --size quick --models v1 --out out/models_quick

Each model (a shipped name, ``o3d_fluidsurf.model.registry``, or a model file's path)
becomes the method ``ours-<name>`` (:func:`common.register_models`) and is measured by:

* **speed**: FLOPs per output node, ``stats["network_flops"] / stats["nodes_inferred"]``
  of a real ``reconstruct`` (and the dense form's count per node of an unbounded box,
  :func:`o3d_fluidsurf.model.network.dense_macs`), and nodes/s on this machine (CPU named
  in the report), one thread, best of ``repeats`` runs of a sphere at 2 ppc;
* **accuracy**: ``training.evaluate``'s table (sphere at 1/2/4/8 ppc, torus, capped
  cylinder; RMS of the vertices' signed distance about its mean, in Δx), the isolated
  particle's radius and closedness, two particles 1.5Δx and 6Δx apart (components);
* the **experiments** of this package with the baselines beside the models: Enright E
  at t = 0, T/4, T/2 (and the mean) for the sphere and the bumpy sphere with the
  topology of the T/2 mesh (holes = handles, by the Euler characteristic), rigid-motion
  coherence, density-sweep roughness, merging (monotone, holes of the sheet);
* the **merging distance**: the spacing at which the line (and the plane) of the merging
  experiment becomes one component, bisected between the two frames that bracket it;
* the **collision frame**: a SPlisHSPlasH double dam break at the collision
  (``tests/data/double_dam_break_frame_26_4732_particles.vtk``), its mesh's connected
  pieces (the spray's droplets) and handles, and a picture of every method side by side.

``gates`` applies issue #16's acceptance to every model against a reference model
(``v1``) and splashsurf; ``gates_24`` issue #24's gates for the default (they replace
#16's; the spray gate reads ``<out>/family/spray.json``, written by
``python -m pipelines.investigations.spray_topology --json``). One-pass models (issue #24)
are measured like the others; their FLOPs per node are per fine node. Results are cached
per unit like every experiment here.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import InputError

from . import common as C

__all__ = [
    "BASELINES",
    "CONFIGS",
    "EXPERIMENTS_USED",
    "collision_topology",
    "gates",
    "main",
    "merge_distance",
    "run",
    "write_markdown",
]

#: The experiments of the table (report order), and the baselines run beside the models.
EXPERIMENTS_USED = ("enright", "rigid", "density", "merging")
BASELINES = ("splashsurf", "zhu_bridson")

CONFIGS: dict[str, dict[str, Any]] = {
    "tiny": {
        "speed": {"radius": 0.06, "dx": 0.02, "ppc": 2.0, "repeats": 1, "seed": 5},
        "accuracy": {"ppcs": [2.0], "radius": 0.1, "shapes": False, "seed": 99},
        "bisect": 2,
    },
    "quick": {
        "speed": {"radius": 0.15, "dx": 0.01, "ppc": 2.0, "repeats": 3, "seed": 5},
        "accuracy": {"ppcs": [1.0, 2.0, 4.0, 8.0], "radius": 0.25, "shapes": True, "seed": 99},
        "bisect": 5,
    },
    "full": {
        "speed": {"radius": 0.25, "dx": 0.01, "ppc": 2.0, "repeats": 3, "seed": 5},
        "accuracy": {"ppcs": [1.0, 2.0, 4.0, 8.0], "radius": 0.25, "shapes": True, "seed": 99},
        "bisect": 6,
    },
}


# --------------------------------------------------------------------------- units


def _speed(model: str, cfg: dict[str, Any]) -> dict[str, Any]:
    import torch

    from o3d_fluidsurf.engine.reconstruct import reconstruct
    from o3d_fluidsurf.model.checkpoints import load_model
    from o3d_fluidsurf.model.network import SHRINK, dense_macs
    from o3d_fluidsurf.model.one_pass import HEAD_STAGGER, head_of, one_pass_dense_macs
    from training.shapes import Sphere

    net = load_model(model, None)  # any head: the engine follows the checkpoint's (issue #24)
    head = head_of(net)
    dx = cfg["dx"]
    pts = C.sample_volume(Sphere(np.array([0.5, 0.5, 0.5]), cfg["radius"]), dx, cfg["ppc"], cfg["seed"])
    reconstruct(pts[: max(len(pts) // 20, 50)], dx, model=net, progress=False)  # compile and warm up
    best: dict[str, Any] | None = None
    for _ in range(int(cfg["repeats"])):
        t0 = time.perf_counter()
        s = reconstruct(pts, dx, model=net, progress=False)
        wall = time.perf_counter() - t0
        inf = float(s.stats["timings_s"]["inference"])
        if best is None or inf < best["inference_s"]:
            best = {"wall_s": wall, "inference_s": inf, "stats": s.stats}
    assert best is not None
    st = best["stats"]
    box = 64
    if head == HEAD_STAGGER:
        macs = sum(dense_macs(net.channels, net.hidden, (box, box, box)).values())
        fine_per_node = 1  # one output per node of the dense box
    else:  # one pass: 8 fine values per coarse node of the box
        macs = sum(one_pass_dense_macs(net.inputs, net.channels, net.hidden, (box, box, box)).values())
        fine_per_node = 8
    nodes = int(st["nodes_inferred"])
    return {
        "channels": list(net.channels),
        "hidden": list(net.hidden),
        "particles": int(len(pts)),
        "nodes_inferred": nodes,
        "nodes_computed": int(st["nodes_computed"]),
        "network_flops": int(st["network_flops"]),
        "flops_per_node": float(st["network_flops"]) / max(nodes, 1),
        "head": head,
        "dense_flops_per_node": 2.0 * macs / (fine_per_node * (box - SHRINK) ** 3),
        "inference_s": best["inference_s"],
        "wall_s": best["wall_s"],
        "nodes_per_s_inference": nodes / best["inference_s"],
        "nodes_per_s_wall": nodes / best["wall_s"],
        "threads": int(torch.get_num_threads()),
        "precision": st.get("precision"),
    }


def _accuracy(model: str, cfg: dict[str, Any]) -> dict[str, Any]:
    from training import evaluate as ev

    spheres = ev.sphere_table(model, cfg["seed"], tuple(cfg["ppcs"]), radius=cfg["radius"])
    shapes = ev.other_shapes(model, cfg["seed"]) if cfg["shapes"] else []
    iso = ev.isolated(model)
    return {"spheres": spheres, "shapes": shapes, "isolated": iso}


def _line_or_plane_components(method: Any, case: str, spacing: float, mcfg: dict[str, Any]) -> int | None:
    from . import merging as M

    h = mcfg["h"]
    run = C.run_method(method, M.scene(case, spacing, mcfg), h, C.nominal_spacing(2.0 * h, mcfg["ppc"]))
    return None if run.surface is None else C.inside_components(run.surface)


def merge_distance(
    method: Callable[..., Any], case: str, merging_result: dict[str, Any], mcfg: dict[str, Any], steps: int
) -> dict[str, Any]:
    """The spacing (Δx) at which ``case`` of the merging experiment becomes one component.

    The frames give a bracket: the first frame with one component and the frame before
    it; ``steps`` bisections of the scene between them narrow it (each reconstructs the
    scene at the middle spacing). Returns ``{"spacing_dx", "half_width_dx", "bracket_dx"}``;
    ``spacing_dx`` is None when the case never joins or is joined from the first frame
    (``"joined_from_start"``).
    """
    rows = merging_result["rows"]
    s = [r["spacing_dx"] for r in rows]
    comps = [r["components"] for r in rows]
    first = next((k for k, c in enumerate(comps) if c == 1), None)
    if first is None:
        return {"spacing_dx": None, "half_width_dx": None, "bracket_dx": None, "note": "never one component"}
    if first == 0:
        return {"spacing_dx": None, "half_width_dx": None, "bracket_dx": [s[0], None], "note": "joined_from_start"}
    lo, hi = s[first], s[first - 1]  # joined at lo, not at hi
    dx = 2.0 * mcfg["h"]
    for _ in range(int(steps)):
        mid = 0.5 * (lo + hi)
        if _line_or_plane_components(method, case, mid * dx, mcfg) == 1:
            lo = mid
        else:
            hi = mid
    return {"spacing_dx": 0.5 * (lo + hi), "half_width_dx": 0.5 * (hi - lo), "bracket_dx": [s[first], s[first - 1]]}


# --------------------------------------------------------------------------- run


#: The double dam break at the collision, where splashsurf shows a spray of droplets.
COLLISION_FRAME = "double_dam_break_frame_26_4732_particles.vtk"


def collision_topology(method: Any, name: str, panels: Path) -> dict[str, Any]:
    """One method on the collision frame → pieces and handles of its mesh, its picture."""
    import o3d_fluidsurf as fs
    from o3d_fluidsurf.formats.particle_files import read_particles

    from . import real_frames as R

    x = read_particles(R.frame_paths([COLLISION_FRAME])[0])
    dx = fs.suggest_voxel_size(x, R.PPC)
    run = C.run_method(method, x, dx / 2.0, C.nominal_spacing(dx, R.PPC))
    if run.surface is None:
        return {"pieces": None, "handles": None, "seconds": run.seconds, "error": run.error, "panel": None}
    mesh = run.surface.to_mesh()
    topo = C.mesh_topology(mesh)
    pic = C.render_panel(
        mesh, panels / f"collision_{name}.png", up="y", view=(25.0, -60.0), panel_px=420, max_triangles=80_000
    )
    print(f"  collision {name:20s} pieces={topo['pieces']} handles={topo['genus']} ({run.seconds:.1f}s)", flush=True)
    return {
        "pieces": topo["pieces"],
        "handles": topo["genus"],
        "seconds": run.seconds,
        "error": run.error,
        "panel": None if pic is None else pic.name,
    }


def _collision_picture(collision: dict[str, Any], methods: Sequence[str], fam: Path) -> Path:
    cells = [
        (
            f"{m}: {collision[m]['pieces']} pieces",
            (fam / "panels" / collision[m]["panel"]) if collision[m].get("panel") else None,
        )
        for m in methods
    ]
    return C.compose_panels(
        [cells[i : i + 3] for i in range(0, len(cells), 3)],
        fam / "collision.png",
        title=f"double dam break at the collision ({COLLISION_FRAME.split('.')[0]})",
        panel_px=420,
    )


def run(
    out_dir: Path,
    size: str,
    models: Sequence[str | os.PathLike[str]],
    baselines: Sequence[str] = BASELINES,
    force: bool = False,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Measure every model (and the baselines in the experiments); write ``out_dir/family/``.

    Returns
    -------
    summary : dict with ``config``, ``size``, ``machine``, ``models`` (label → spec),
    ``speed``/``accuracy`` (label → unit), ``merge`` (method → case → distance),
    ``experiments`` (name → summary), ``rows`` (one per method, the table's figures) and
    ``gates`` (label → gate → passed, figures).
    """
    import importlib

    from pipelines.evaluation import EXPERIMENTS

    cfg = CONFIGS[C.check_size(size)]
    if not models:
        raise InputError("give at least one model (a shipped name or a model file)")
    labels = C.register_models(models)
    C.select_methods(baselines)  # unknown baselines fail before any work
    methods = [*labels, *[b for b in baselines if b not in labels]]
    out = Path(out_dir)
    fam = out / "family"
    fam.mkdir(parents=True, exist_ok=True)
    machine = C.machine_info()
    experiments: dict[str, Any] = {}
    for name in EXPERIMENTS_USED:
        log(f"[{time.strftime('%H:%M:%S')}] {name} ({size}) for {', '.join(methods)} …")
        experiments[name] = importlib.import_module(f"pipelines.evaluation.{EXPERIMENTS[name]}").run(
            out, size, methods, force
        )
    speed, accuracy = {}, {}
    for label in labels:
        spec = C.MODEL_SPECS[label]
        model = spec["model"] if spec["member"] is not None else spec["path"]
        ident = {"method": label, **C.method_identity(label)}
        log(f"[{time.strftime('%H:%M:%S')}] speed and accuracy of {label} …")
        speed[label] = C.unit(
            fam / f"speed_{label}.json",
            {**cfg["speed"], **ident, "cpu": machine["cpu"]},
            force,
            lambda m=model: _speed(m, cfg["speed"]),
        )
        accuracy[label] = C.unit(
            fam / f"accuracy_{label}.json",
            {**cfg["accuracy"], **ident},
            force,
            lambda m=model: _accuracy(m, cfg["accuracy"]),
        )
    from . import merging as M

    mcfg = M.CONFIGS[size]
    selected = C.select_methods(methods)
    merge: dict[str, Any] = {}
    for m in methods:
        merge[m] = C.unit(
            fam / f"merge_{m}.json",
            {**mcfg, "bisect": cfg["bisect"], "method": m, **C.method_identity(m)},
            force,
            lambda m=m: {
                case: merge_distance(selected[m], case, experiments["merging"]["cases"][case][m], mcfg, cfg["bisect"])
                for case in M.CASES
            },
        )
    (fam / "panels").mkdir(exist_ok=True)
    collision = {
        m: C.unit(
            fam / f"collision_{m}.json",
            {"frame": COLLISION_FRAME, "method": m, **C.method_identity(m)},
            force,
            lambda m=m: collision_topology(selected[m], m, fam / "panels"),
            fam / "panels",
        )
        for m in methods
    }
    rows = _rows(labels, methods, speed, accuracy, merge, experiments)
    for row in rows:
        row["collision"] = {k: collision[row["method"]].get(k) for k in ("pieces", "handles")}
    summary = {
        "config": cfg,
        "size": size,
        "machine": machine,
        "models": {label: {k: v for k, v in C.MODEL_SPECS[label].items() if k != "path"} for label in labels},
        "methods": methods,
        "speed": speed,
        "accuracy": accuracy,
        "merge": merge,
        "collision": collision,
        "rows": rows,
        "gates": gates(rows, labels),
        "gates_24": gates_24(rows, labels, merge_components(experiments), load_spray(fam / "spray.json")),
    }
    _sheet_picture(experiments["enright"], [*labels, *[b for b in ("splashsurf",) if b in methods]], fam)
    _collision_picture(collision, methods, fam)
    C.write_json(fam / "summary.json", summary)
    C.write_csv(fam / "family.csv", [_flat(r) for r in rows])
    return summary


def merge_components(experiments: dict[str, Any]) -> dict[str, dict[str, list[int | None]]]:
    """method -> case -> the merging experiment's component count per frame."""
    out: dict[str, dict[str, list[int | None]]] = {}
    for case, per in experiments["merging"]["cases"].items():
        for m, res in per.items():
            out.setdefault(m, {})[case] = list(res.get("components") or [])
    return out


def load_spray(path: Path) -> dict[str, dict[str, Any]] | None:
    """The spray-topology rows (``spray_topology --json``) by method, or None if absent."""
    import json

    if not Path(path).is_file():
        return None
    rows = json.loads(Path(path).read_text("utf-8"))
    return {r["method"]: r for r in rows.get("rows", rows) if "method" in r}


def _flat(row: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in row.items():
        if isinstance(v, dict):
            out.update({f"{k}_{a}": b for a, b in v.items()})
        elif isinstance(v, list):
            out[k] = " ".join("" if x is None else str(x) for x in v)
        else:
            out[k] = v
    return out


def _at(res: dict[str, Any], t: float) -> float | None:
    for r in res["rows"]:
        if abs(r["t"] - t) < 1e-9:
            return r["E_h"]
    return None


def _rows(
    labels: Sequence[str],
    methods: Sequence[str],
    speed: dict[str, Any],
    accuracy: dict[str, Any],
    merge: dict[str, Any],
    ex: dict[str, Any],
) -> list[dict[str, Any]]:
    from . import enright as E

    half = str(round(E.PERIOD / 2 / E.FRAME_DT))
    rows = []
    for m in methods:
        row: dict[str, Any] = {"method": m, "model": m in labels}
        if m in labels:
            sp, acc = speed[m], accuracy[m]
            row["widths"] = "-".join(map(str, sp["channels"])) + " / " + "-".join(map(str, sp["hidden"]))
            if sp.get("head", "stagger") != "stagger":
                row["widths"] += f" ({sp['head'].replace('_', ' ')})"
            row.update(
                {
                    k: sp[k]
                    for k in ("flops_per_node", "dense_flops_per_node", "nodes_per_s_inference", "nodes_per_s_wall")
                }
            )
            row["sphere_rms"] = {f"{r['ppc']:g}": r["rms"] for r in acc["spheres"]}
            row["sphere_mean"] = {f"{r['ppc']:g}": r["mean"] for r in acc["spheres"]}
            row["sphere_closed"] = all(bool(r.get("closed")) for r in acc["spheres"])
            for r in acc["shapes"]:
                key = "torus" if r["shape"].startswith("torus") else "cylinder"
                row[f"{key}_rms"] = r["rms"]
                row[f"{key}_mean"] = r["mean"]
            iso = acc["isolated"]
            row["isolated_radius"] = iso["single_radius_mean"]
            row["isolated_closed"] = iso["single_closed"]
            row["pair_components"] = [iso["components_1.5dx"], iso["components_6dx"]]
        for shape, per in ex["enright"]["shapes"].items():
            res = per[m]
            row[f"E_{shape}"] = {
                "0": _at(res, 0.0),
                "T/4": _at(res, E.PERIOD / 4),
                "T/2": _at(res, E.PERIOD / 2),
                "mean": res.get("E_mean_h"),
                "frames": {f"{r['t']:g}": r["E_h"] for r in res["rows"]},
            }
            topo = res.get("topology", {}).get(half)
            row[f"T2_{shape}"] = topo
        rig = ex["rigid"]["cases"]
        row["jitter"] = {case: rig[case][m].get("change_mean_h") for case in rig}
        den = ex["density"]["methods"][m]["rows"]
        row["roughness"] = {f"{r['ppc']:g}": r.get("roughness_h") for r in den}
        mg = ex["merging"]["cases"]
        row["monotonic"] = {case: mg[case][m]["monotonic"] for case in mg}
        row["sheet_holes"] = (mg["plane"][m].get("final") or {}).get("holes")
        row["merge_dx"] = {case: merge[m][case].get("spacing_dx") for case in mg}
        row["merge_pm_dx"] = {case: merge[m][case].get("half_width_dx") for case in mg}
        row["merge_note"] = {case: merge[m][case].get("note") for case in mg if merge[m][case].get("note")}
        rows.append(row)
    return rows


def _sheet_picture(enright: dict[str, Any], methods: Sequence[str], fam: Path) -> Path | None:
    """The T/2 sheet of every model beside splashsurf's (one row per shape)."""
    from . import enright as E

    half = str(round(E.PERIOD / 2 / E.FRAME_DT))
    panels = Path(fam).parent / "enright" / "panels"
    grid, labels = [], []
    for shape, per in enright["shapes"].items():
        if not any(per[m]["panels"].get(half) for m in methods):
            continue
        grid.append([(m, (panels / per[m]["panels"][half]) if per[m]["panels"].get(half) else None) for m in methods])
        labels.append(E.SHAPE_TITLES[shape])
    if not grid:
        return None
    return C.compose_panels(
        grid,
        fam / "sheet_T2.png",
        row_labels=labels,
        title=f"Enright at t = T/2 = {E.PERIOD / 2:g} s (iso = calibrated offset)",
    )


# --------------------------------------------------------------------------- gates

#: Issue #16's acceptance: tolerances of "no regression against today's default".
SPHERE_RMS_TOL = 0.05
JITTER_TOL = 0.10
ISOLATED_RADIUS_TOL = 0.15
LINE_MERGE_DX, LINE_MERGE_TOL = 2.0, 0.3
E_MEAN_FACTOR = 0.9


def _holes(topo: dict[str, Any] | None) -> int | None:
    return None if topo is None else int(topo["genus"])


def gates(rows: Sequence[dict[str, Any]], labels: Sequence[str], reference: str = "ours-v1") -> dict[str, Any]:
    """Issue #16's gates for every model: ``{label: {gate: {"pass": bool | None, "why": str}}}``.

    Against splashsurf (row ``splashsurf``) on Enright (sphere and bumpy sphere): E at
    every evaluated frame ≤ splashsurf's; mean E ≤ 0.9× the reference model's; no holes
    (handles of the T/2 mesh) where splashsurf has none. Against the reference model:
    sphere RMS at 2 ppc at most +5 %; rigid-motion jitter (both motions) at most +10 %;
    the isolated particle closed with a radius within 15 % of Δx; merging monotone, no
    holes in the sheet. The line joins at 2.0 ± 0.3Δx. On the collision frame the mesh has
    at least as many pieces as splashsurf's (the droplets it keeps are kept). ``pass`` is None where a figure
    is missing (a method not run, a size without the figure).
    """
    by = {r["method"]: r for r in rows}
    ref = by.get(reference)
    ss = by.get("splashsurf")
    out: dict[str, Any] = {}
    for label in labels:
        r = by[label]
        g: dict[str, Any] = {}

        def put(name: str, ok: bool | None, why: str, g: dict[str, Any] = g) -> None:
            g[name] = {"pass": ok, "why": why}

        shapes = [k[2:] for k in r if k.startswith("E_")]
        if ss is not None and shapes:
            worse = []
            for s in shapes:
                mine, theirs = r[f"E_{s}"]["frames"], ss[f"E_{s}"]["frames"]
                for t, e in mine.items():
                    if e is None or theirs.get(t) is None or e > theirs[t]:
                        worse.append(f"{s} t={t}: {_f(e)} vs {_f(theirs.get(t))}")
            put("E every frame <= splashsurf", not worse, "; ".join(worse) or "every frame")
            holes = []
            for s in shapes:
                mine_h, theirs_h = _holes(r.get(f"T2_{s}")), _holes(ss.get(f"T2_{s}"))
                if mine_h is None or theirs_h is None:
                    holes.append(f"{s}: not measured")
                elif theirs_h == 0 and mine_h > 0:
                    holes.append(f"{s}: {mine_h} handles, splashsurf 0")
            put("no T/2 holes where splashsurf has none", not holes, "; ".join(holes) or "none")
        if ref is not None and shapes:
            worse = []
            for s in shapes:
                e, e0 = r[f"E_{s}"]["mean"], ref[f"E_{s}"]["mean"]
                if e is None or e0 is None or e > E_MEAN_FACTOR * e0:
                    worse.append(f"{s}: {_f(e)} vs 0.9 × {_f(e0)} = {_f(E_MEAN_FACTOR * e0 if e0 else None)}")
            put("mean E <= 0.9x v1", not worse, "; ".join(worse) or "both shapes")
        if ref is not None and "sphere_rms" in r and "2" in r["sphere_rms"]:
            a, b = r["sphere_rms"]["2"], ref["sphere_rms"]["2"]
            put("sphere RMS 2 ppc <= +5 %", a <= (1 + SPHERE_RMS_TOL) * b, f"{a:.4f} vs {b:.4f} Δx ({_pct(a, b)})")
        if ref is not None:
            bad = [
                f"{c}: {_f(v, '.4f')} vs {_f(ref['jitter'].get(c), '.4f')} h ({_pct(v, ref['jitter'].get(c))})"
                for c, v in r["jitter"].items()
            ]
            ok = all(
                v is not None and ref["jitter"].get(c) is not None and v <= (1 + JITTER_TOL) * ref["jitter"][c]
                for c, v in r["jitter"].items()
            )
            put("rigid jitter <= +10 %", ok, "; ".join(bad))
        if "isolated_radius" in r:
            rad, closed = r["isolated_radius"], r["isolated_closed"]
            ok = bool(closed) and rad is not None and abs(rad - 1.0) <= ISOLATED_RADIUS_TOL
            put(
                "isolated closed, radius 1 ± 0.15 Δx",
                ok,
                f"radius {_f(rad)} Δx, {'closed' if closed else 'not closed'}",
            )
        mono = r["monotonic"]
        holes = r.get("sheet_holes")
        put(
            "merging monotone, no sheet holes",
            all(mono.values()) and holes is not None and holes == 0.0,
            ", ".join(f"{c} {'monotone' if v else 'not monotone'}" for c, v in mono.items())
            + f", sheet holes {_f(holes * 100 if holes is not None else None, '.1f')} %",
        )
        mine_c, theirs_c = (r.get("collision") or {}).get("pieces"), ((ss or {}).get("collision") or {}).get("pieces")
        put(
            "collision frame: pieces >= splashsurf",
            None if mine_c is None or theirs_c is None else mine_c >= theirs_c,
            f"{mine_c if mine_c is not None else '—'} vs {theirs_c if theirs_c is not None else '—'} pieces",
        )
        line = r["merge_dx"].get("line")
        put(
            "line joins at 2.0 ± 0.3 Δx",
            None if line is None else abs(line - LINE_MERGE_DX) <= LINE_MERGE_TOL,
            f"{_f(line, '.2f')} ± {_f(r['merge_pm_dx'].get('line'), '.2f')} Δx"
            + (f" ({r['merge_note']['line']})" if "line" in r["merge_note"] else ""),
        )
        out[label] = g
    return out


#: Issue #24's gates for the default (they replace #16's): tolerances.
G24_E_FRAME_FACTOR = 1.05  # E at every frame <= 1.05x splashsurf's
G24_JITTER_V1 = 1.5  # jitter <= 1.5x v1's ...
G24_JITTER_SPLASHSURF = 0.33  # ... and <= 0.33x splashsurf's
G24_SHAPE_RMS_V1 = 1.10  # sphere RMS at 2 ppc, torus, cylinder <= 1.10x v1's


def monotone_but_specks(counts: Sequence[int | None]) -> tuple[bool, list[int]]:
    """Whether a merging run's component counts never increase, allowing one-frame specks.

    A speck is frame ``i`` whose count exceeds frame ``i - 1``'s by at most
    ``max(2, 5 %)`` of it (a few small pieces, e.g. where two pieces touch) while frame
    ``i + 1``'s is back at or below frame ``i - 1``'s. Returns ``(monotone, speck frames)``;
    any other increase — a line breaking into more pieces than it has particles is no
    speck — or a missing count is not monotone.
    """
    c = list(counts)
    if any(v is None for v in c):
        return False, []
    specks: list[int] = []
    for i in range(1, len(c)):
        if c[i] > c[i - 1]:  # type: ignore[operator]
            small = c[i] - c[i - 1] <= max(2, math.ceil(0.05 * c[i - 1]))  # type: ignore[operator]
            if small and i + 1 < len(c) and c[i + 1] <= c[i - 1]:  # type: ignore[operator]
                specks.append(i)
            else:
                return False, specks
    return True, specks


def gates_24(
    rows: Sequence[dict[str, Any]],
    labels: Sequence[str],
    components: dict[str, dict[str, Sequence[int | None]]] | None = None,
    spray: dict[str, dict[str, Any]] | None = None,
    reference: str = "ours-v1",
) -> dict[str, Any]:
    """Issue #24's gates for the default: ``{label: {gate: {"pass": bool | None, "why": str}}}``.

    Enright (sphere and bumpy sphere): E at every frame <= 1.05x splashsurf's and mean E <=
    the reference's (``v1``). Rigid-motion jitter (both motions) <= 1.5x v1's and <= 0.33x
    splashsurf's. Sphere RMS at 2 ppc, torus and cylinder each <= 1.10x v1's. The isolated
    particle closed, radius 1 +- 0.15 dx. Merging: line and plane monotone, a one-frame speck
    allowed (``components``: method -> case -> counts per frame; named where), no sheet holes.
    Spray topology (``spray``: method -> {"pieces", "handles"} of the 200 K dam break,
    :mod:`pipelines.investigations.spray_topology`): handles <= v1's, pieces >= v1's.
    ``pass`` is None where a figure is missing.
    """
    by = {r["method"]: r for r in rows}
    ref, ss = by.get(reference), by.get("splashsurf")
    out: dict[str, Any] = {}
    for label in labels:
        r = by[label]
        g: dict[str, Any] = {}

        def put(name: str, ok: bool | None, why: str, g: dict[str, Any] = g) -> None:
            g[name] = {"pass": ok, "why": why}

        shapes = [k[2:] for k in r if k.startswith("E_")]
        if ss is not None and ref is not None and shapes:
            bad, notes = [], []
            for s in shapes:
                mine, theirs = r[f"E_{s}"]["frames"], ss[f"E_{s}"]["frames"]
                worst = max(
                    ((e / theirs[t], t) for t, e in mine.items() if e is not None and theirs.get(t)), default=None
                )
                for t, e in mine.items():
                    if e is None or theirs.get(t) is None or e > G24_E_FRAME_FACTOR * theirs[t]:
                        bad.append(f"{s} t={t}: {_f(e)} vs {_f(theirs.get(t))} ({_pct(e, theirs.get(t))})")
                e, e0 = r[f"E_{s}"]["mean"], ref[f"E_{s}"]["mean"]
                if e is None or e0 is None or e > e0:
                    bad.append(f"{s} mean {_f(e)} vs v1 {_f(e0)} ({_pct(e, e0)})")
                notes.append(
                    f"{s}: worst frame {worst[0]:.2f}x splashsurf at t={worst[1]}, mean {_f(e)} vs v1 {_f(e0)}"
                    if worst
                    else f"{s}: —"
                )
            put("Enright: every frame <= 1.05x splashsurf, mean <= v1", not bad, "; ".join(bad) or "; ".join(notes))
        if ref is not None and ss is not None:
            bad, notes = [], []
            for c, v in r["jitter"].items():
                v1, vs = ref["jitter"].get(c), ss["jitter"].get(c)
                if v is None or v1 is None or vs is None:
                    bad.append(f"{c}: not measured")
                    continue
                what = f"{c}: {v:.4f} h = {v / v1:.2f}x v1, {v / vs:.3f}x splashsurf"
                (bad if v > G24_JITTER_V1 * v1 or v > G24_JITTER_SPLASHSURF * vs else notes).append(what)
            put("jitter <= 1.5x v1 and <= 0.33x splashsurf", not bad, "; ".join(bad + notes))
        if ref is not None and "sphere_rms" in r:
            pairs = [
                ("sphere 2 ppc", r["sphere_rms"].get("2"), ref["sphere_rms"].get("2")),
                ("torus", r.get("torus_rms"), ref.get("torus_rms")),
                ("cylinder", r.get("cylinder_rms"), ref.get("cylinder_rms")),
            ]
            ok = all(a is not None and b is not None and a <= G24_SHAPE_RMS_V1 * b for _, a, b in pairs)
            put(
                "RMS sphere 2 ppc, torus, cylinder <= 1.10x v1",
                ok,
                "; ".join(f"{n}: {_f(a, '.4f')} vs {_f(b, '.4f')} ({_pct(a, b)})" for n, a, b in pairs),
            )
        if "isolated_radius" in r:
            rad, closed = r["isolated_radius"], r["isolated_closed"]
            put(
                "isolated closed, radius 1 ± 0.15 Δx",
                bool(closed) and rad is not None and abs(rad - 1.0) <= ISOLATED_RADIUS_TOL,
                f"radius {_f(rad)} Δx, {'closed' if closed else 'not closed'}",
            )
        holes = r.get("sheet_holes")
        parts, ok = [], holes is not None and holes == 0.0
        for case, mono in r["monotonic"].items():
            counts = (components or {}).get(label, {}).get(case)
            if counts is None:
                parts.append(f"{case} {'monotone' if mono else 'not monotone'}")
                ok = ok and bool(mono)
                continue
            m2, specks = monotone_but_specks(counts)
            ok = ok and m2
            parts.append(
                f"{case} {'monotone' if m2 else 'not monotone'}"
                + (f" (one-frame speck at frame {', '.join(map(str, specks))}: {counts})" if specks else "")
                + ("" if m2 else f" ({counts})")
            )
        put(
            "merging monotone (one-frame speck allowed), no sheet holes",
            ok,
            ", ".join(parts) + f", sheet holes {_f(holes * 100 if holes is not None else None, '.1f')} %",
        )
        mine, base = (spray or {}).get(label), (spray or {}).get(reference)
        if mine is None or base is None or "pieces" not in mine or "pieces" not in base:
            put("spray (200 K dam break): handles <= v1, pieces >= v1", None, "not measured")
        else:
            put(
                "spray (200 K dam break): handles <= v1, pieces >= v1",
                mine["handles"] <= base["handles"] and mine["pieces"] >= base["pieces"],
                f"{mine['pieces']:,} pieces, {mine['handles']} handles vs v1 {base['pieces']:,}, {base['handles']}",
            )
        out[label] = g
    return out


def passes_all(g: dict[str, Any]) -> bool:
    """Every gate of one model passed (a gate that could not be measured does not pass)."""
    return bool(g) and all(v["pass"] is True for v in g.values())


# --------------------------------------------------------------------------- markdown


def _f(v: Any, fmt: str = ".3f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return format(v, fmt)


def _pct(a: Any, b: Any) -> str:
    if a is None or b is None or not b:
        return "—"
    return f"{(a / b - 1) * 100:+.1f} %"


def _triple(d: dict[str, Any] | None, keys: Sequence[str], fmt: str = ".3f") -> str:
    if not d:
        return "—"
    return " / ".join(_f(d.get(k), fmt) for k in keys)


def write_markdown(summary: dict[str, Any], md: Path, command: str, fam_dir: Path) -> str:
    """The family table, the gates and the T/2 picture as markdown (returned and written to ``md``)."""
    from o3d_fluidsurf.formats.atomic import write_atomic

    mach = summary["machine"]
    rows = summary["rows"]
    md = Path(md)
    L = [f"### Model family table (size {summary['size']})\n"]
    L.append(
        f"Produced by `{command}` on {mach['cpu']} ({mach['cores']} cores, shared with other jobs), "
        f"torch {mach['torch']}, {mach['date']}. One thread for torch and numba. Models: "
        + "; ".join(
            f"**{label}** = `{spec['model']}` (sha256 {spec['sha256'][:12]})"
            for label, spec in summary["models"].items()
        )
        + ".\n"
    )
    ppcs = list(next((r["sphere_rms"] for r in rows if r["model"]), {}).keys())
    rough = list(next(iter(rows))["roughness"].keys())
    shapes = [k[2:] for k in rows[0] if k.startswith("E_")]
    header = [
        "method",
        "widths",
        "FLOPs / node (dense box)",
        "nodes/s, network (reconstruct)",
        f"sphere RMS / Δx at {'/'.join(ppcs)} ppc",
        "torus / cylinder RMS / Δx",
        "isolated radius / Δx",
        "pair 1.5Δx / 6Δx: pieces",
    ]
    for s in shapes:
        header += [f"E/h {s}: t=0 / T/4 / T/2 (mean)", f"{s} T/2 mesh: pieces, handles"]
    header += [
        "jitter / h: translate / rotate",
        f"roughness / h at {'/'.join(rough)} ppc",
        "merging monotone: line / plane",
        "sheet holes (%)",
        "joins at / Δx: line / plane",
        "collision frame: pieces, handles",
    ]
    body = []
    for r in rows:
        m = r["model"]
        cells = [
            f"**{r['method']}**" if m else r["method"],
            r.get("widths", "—"),
            f"{r['flops_per_node'] / 1e3:.1f} k ({r['dense_flops_per_node'] / 1e3:.1f} k)" if m else "—",
            f"{r['nodes_per_s_inference'] / 1e3:.0f} k ({r['nodes_per_s_wall'] / 1e3:.0f} k)" if m else "—",
            _triple(r.get("sphere_rms"), ppcs) if m else "—",
            f"{_f(r.get('torus_rms'))} / {_f(r.get('cylinder_rms'))}" if m else "—",
            (f"{_f(r['isolated_radius'])}" + ("" if r["isolated_closed"] else " (open)")) if m else "—",
            " / ".join(str(x) for x in r["pair_components"]) if m else "—",
        ]
        for s in shapes:
            e = r[f"E_{s}"]
            cells.append(_triple(e, ("0", "T/4", "T/2")) + f" ({_f(e.get('mean'))})")
            t = r.get(f"T2_{s}")
            cells.append("—" if not t else f"{t['pieces']}, {t['genus']}")
        cells += [
            _triple(r["jitter"], ("translate", "rotate"), ".4f"),
            _triple(r["roughness"], rough),
            " / ".join("yes" if v else "no" for v in r["monotonic"].values()),
            _f(r["sheet_holes"] * 100 if r["sheet_holes"] is not None else None, ".1f"),
            " / ".join(
                (
                    f"{_f(r['merge_dx'][c], '.2f')} ± {_f(r['merge_pm_dx'][c], '.2f')}"
                    if r["merge_dx"][c] is not None
                    else ("≥ 6 (joined from the start)" if r["merge_note"].get(c) == "joined_from_start" else "never")
                )
                for c in r["merge_dx"]
            ),
            "—"
            if not r.get("collision") or r["collision"]["pieces"] is None
            else f"{r['collision']['pieces']}, {r['collision']['handles']}",
        ]
        body.append(cells)
    L.append("| " + " | ".join(header) + " |")
    L.append("|" + "|".join("---" for _ in header) + "|")
    L.extend("| " + " | ".join(c) + " |" for c in body)
    L.append("")
    L.append(
        "FLOPs / node: `stats['network_flops'] / stats['nodes_inferred']` of the speed run (in brackets: the dense form "
        "on an unbounded box, `dense_macs`, ×2). nodes/s: nodes inferred per second of the network stage (in brackets: "
        "of the whole `reconstruct`), best of the runs, on the sphere of the speed configuration "
        f"({summary['config']['speed']}). Sphere/torus/cylinder: RMS about the mean of the mesh vertices' signed "
        "distance (`training.evaluate`, Δx = 0.02). E: Enright error at the markers, calibrated offset (section 1 of "
        "`docs/results.md`); T/2 mesh: pieces of the mesh at the calibrated iso and handles (holes) from the Euler "
        "characteristic. Jitter: mean frame-to-frame RMS change of φ/‖∇φ‖ (rigid-motion experiment). Joins at: "
        "spacing where the merging experiment's line or plane becomes one component, bisected between the frames. "
        "Collision frame: connected pieces of the mesh of the SPlisHSPlasH double dam break at the collision (the "
        "spray's droplets are pieces of their own) and handles; pictures below.\n"
    )
    if summary.get("gates"):
        L.append("**Issue #16's gates** (pass / FAIL, figures):\n")
        names = list(dict.fromkeys(k for g in summary["gates"].values() for k in g))
        L.append("| model | " + " | ".join(names) + " | all |")
        L.append("|---|" + "|".join("---" for _ in names) + "|---|")
        for label, g in summary["gates"].items():
            cells = []
            for n in names:
                v = g.get(n)
                if v is None:
                    cells.append("—")
                else:
                    word = {True: "pass", False: "**FAIL**", None: "n/a"}[v["pass"]]
                    cells.append(f"{word}: {v['why']}")
            L.append(f"| {label} | " + " | ".join(cells) + f" | {'pass' if passes_all(g) else '**FAIL**'} |")
        L.append("")
    if summary.get("gates_24"):
        L.append(
            "**Issue #24's gates for the default** (pass / FAIL, figures; they replace #16's; issue #24 applies them "
            "at the report's full size, this table's size is above):\n"
        )
        names = list(dict.fromkeys(k for g in summary["gates_24"].values() for k in g))
        L.append("| model | " + " | ".join(names) + " | all |")
        L.append("|---|" + "|".join("---" for _ in names) + "|---|")
        for label, g in summary["gates_24"].items():
            cells = []
            for n in names:
                v = g.get(n)
                word = "—" if v is None else {True: "pass", False: "**FAIL**", None: "n/a"}[v["pass"]]
                cells.append(word if v is None else f"{word}: {v['why']}")
            L.append(f"| {label} | " + " | ".join(cells) + f" | {'pass' if passes_all(g) else '**FAIL**'} |")
        L.append("")
    pic = Path(fam_dir) / "sheet_T2.png"
    if pic.is_file():
        L.append(f"![T/2 sheets]({os.path.relpath(pic, md.parent)})\n")
    pic = Path(fam_dir) / "collision.png"
    if pic.is_file():
        L.append(f"![double dam break at the collision]({os.path.relpath(pic, md.parent)})\n")
    text = "\n".join(L) + "\n"
    write_atomic(md, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    return text


#: Where the family tables are quoted, and the markers around them in the model card.
MODEL_CARD = C.ROOT / "training" / "MODEL_CARD.md"
CARD_MARKERS = ("<!-- family-tables:start -->", "<!-- family-tables:end -->")
RESULTS_MD = C.ROOT / "docs" / "results.md"
MODELS_MD = C.ROOT / "docs" / "results" / "models.md"
MODELS_HEAD = (
    "One row per model (issue #16), produced by the evaluation code with `--models`; the gates are issue #16's "
    "acceptance and, where a table has them, issue #24's gates for the default (which replace #16's); the choice "
    "of the default and the members' entries are in "
    "[training/MODEL_CARD.md](../../training/MODEL_CARD.md#model-family-and-selection-issue-16)."
)


def _relink(text: str, src_dir: Path, dst_dir: Path) -> str:
    """Markdown links of ``text`` (relative to ``src_dir``) made relative to ``dst_dir``."""
    import re

    def fix(m: "re.Match[str]") -> str:
        return f"]({os.path.relpath((src_dir / m.group(1)).resolve(), dst_dir.resolve())}{m.group(2) or ''})"

    return re.sub(r"\]\((?![a-z]+:|/|#)([^)#]+)(#[^)]*)?\)", fix, text)


def results_section(dst_dir: Path) -> str:
    """The "Model family" section of a report in ``dst_dir``: ``docs/results/models.md`` relinked ("" if absent)."""
    if not MODELS_MD.is_file():
        return ""
    text = _relink(MODELS_MD.read_text("utf-8").strip(), MODELS_MD.parent, dst_dir)
    return "## Model family (issue #16)\n\n" + text + "\n"


def sync_docs(sizes: Sequence[str] = ("full", "quick")) -> list[Path]:
    """Copy the tables ``docs/results/models_<size>/family.md`` into ``docs/results/models.md``,
    the "Model family" section of ``docs/results.md`` and the marked block of the model card."""
    import re

    from o3d_fluidsurf.formats.atomic import write_atomic

    res = MODELS_MD.parent
    tables = [(res / f"models_{z}" / "family.md") for z in sizes]
    missing = [str(t) for t in tables if not t.is_file()]
    if missing:
        raise InputError(f"no family table at {', '.join(missing)}: run the family for those sizes first")
    body = "\n\n".join(_relink(t.read_text("utf-8").strip(), t.parent, res) for t in tables)
    written = []

    def put(path: Path, text: str) -> None:
        write_atomic(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
        written.append(path)

    put(MODELS_MD, MODELS_HEAD + "\n\n" + body + "\n")
    results = RESULTS_MD.read_text("utf-8")
    head = "## Model family (issue #16)\n"
    if head in results:
        start = results.index(head)
        nxt = results.find("\n**Reading of this run**", start)
        end = nxt + 1 if nxt >= 0 else len(results)
        put(RESULTS_MD, results[:start] + results_section(RESULTS_MD.parent) + "\n" + results[end:])
    card = MODEL_CARD.read_text("utf-8")
    a, b = CARD_MARKERS
    if a in card and b in card:
        # the card quotes the tables one heading level down
        block = re.sub(
            r"^### Model family table", "#### Model family table", _relink(body, res, MODEL_CARD.parent), flags=re.M
        )
        put(MODEL_CARD, card[: card.index(a) + len(a)] + "\n" + block + "\n" + card[card.index(b) :])
    return written


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--size", choices=C.SIZES, default="quick")
    ap.add_argument("--out", type=Path, default=None, help="experiment folders (default out/models_<size>)")
    ap.add_argument("--md", type=Path, default=None, help="table file (default <out>/family.md)")
    ap.add_argument("--models", type=lambda s: [m for m in s.split(",") if m], required=True)
    ap.add_argument("--baselines", type=lambda s: [m for m in s.split(",") if m], default=list(BASELINES))
    ap.add_argument("--force", action="store_true")
    ap.add_argument(
        "--sync-docs",
        action="store_true",
        help="only copy docs/results/models_{full,quick}/family.md into docs/results/models.md, docs/results.md "
        "and training/MODEL_CARD.md",
    )
    if argv is None:
        argv = sys.argv[1:]
    if "--sync-docs" in argv:
        for p in sync_docs():
            print(f"wrote {p}")
        return 0
    a = ap.parse_args(argv)
    out = (a.out or C.ROOT / "out" / f"models_{a.size}").resolve()
    md = (a.md or out / "family.md").resolve()
    C.set_single_thread()
    s = run(out, a.size, a.models, a.baselines, a.force)
    cmd = f"python -m pipelines.evaluation.family --size {a.size} --models {','.join(a.models)} --out {os.path.relpath(out, C.ROOT)}"
    print(write_markdown(s, md, cmd, out / "family"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
