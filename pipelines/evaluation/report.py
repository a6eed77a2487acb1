"""Run every evaluation experiment and write the results report (issue #4).

    python -m pipelines.evaluation.report --size full      # paper resolution → docs/results.md, docs/results/
    python -m pipelines.evaluation.report --size quick     # a few minutes → out/report_quick/results.md
    python -m pipelines.evaluation.report --size quick --methods ours,pahi --only enright,rigid --force

Each experiment (``pipelines/evaluation/``) writes its raw numbers (CSV/JSON), plots and
pictures under ``<out>/<experiment>/`` and reuses the per-method results already there
that were made with the same configuration (``--force`` recomputes), so an interrupted
run resumes where it stopped. The report is regenerated from those files every time.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# Before numpy/torch/numba are imported: their thread pools read these once.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np

from pipelines.evaluation import EXPERIMENTS
from pipelines.evaluation import common as C

__all__ = ["main", "run_all", "write_report"]

ROOT = C.ROOT

DEFAULT_OUT = {
    "full": ROOT / "docs" / "results",
    "quick": ROOT / "out" / "report_quick",
    "tiny": ROOT / "out" / "report_tiny",
}
DEFAULT_MD = {
    "full": ROOT / "docs" / "results.md",
    "quick": ROOT / "out" / "report_quick" / "results.md",
    "tiny": ROOT / "out" / "report_tiny" / "results.md",
}


def _module(name: str) -> Any:
    return importlib.import_module(f"pipelines.evaluation.{EXPERIMENTS[name]}")


def run_all(
    out: Path,
    size: str,
    methods: Sequence[str] | None,
    only: Sequence[str] | None,
    force: bool,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run the selected experiments in report order; returns ``{experiment: summary}`` and their times."""
    names = list(EXPERIMENTS) if only is None else list(only)
    unknown = [n for n in names if n not in EXPERIMENTS]
    if unknown:
        raise C.InputError(f"unknown experiments {unknown}; known: {list(EXPERIMENTS)}")
    C.select_methods(methods)  # fail early on an unknown method name
    out.mkdir(parents=True, exist_ok=True)
    timings_path = out / "timings.json"
    timings = C.read_json(timings_path) if timings_path.is_file() else {}
    results: dict[str, Any] = {}
    for name in names:
        log(f"[{time.strftime('%H:%M:%S')}] {name} ({size}) …")
        t0 = time.perf_counter()
        results[name] = _module(name).run(out, size, methods, force)
        dt = time.perf_counter() - t0
        # A run that found everything cached took seconds: keep the time of the run that computed it.
        if dt > 0.5 * timings.get(name, {}).get("seconds", 0.0) or force:
            timings[name] = {"seconds": dt, "size": size, "date": time.strftime("%Y-%m-%d %H:%M")}
        C.write_json(timings_path, timings)
        log(f"[{time.strftime('%H:%M:%S')}] {name} done in {dt:.0f} s")
    return {"results": results, "timings": timings}


# --------------------------------------------------------------------------- report text


def _f(v: Any, fmt: str = ".3f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return format(v, fmt)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _img(md_dir: Path, path: Path, alt: str) -> str:
    return f"![{alt}]({os.path.relpath(path, md_dir)})"


def _probe_parameters(methods: Sequence[str] | None) -> dict[str, dict[str, Any]]:
    """Each method's signature defaults and the settings it reports in ``stats`` on a small ball."""
    from training.shapes import Sphere

    ball = C.sample_volume(Sphere(np.array([0.5, 0.5, 0.5]), 0.1), 0.02, 2.0, 0)
    out = {}
    for name, fn in C.select_methods(methods).items():
        sig = {
            k: p.default
            for k, p in inspect.signature(fn).parameters.items()
            if p.default is not inspect.Parameter.empty
        }
        run = C.run_method(fn, ball, 0.01, C.nominal_spacing(0.02, 2.0))
        stats = (
            {}
            if run.surface is None
            else {
                k: v
                for k, v in run.surface.stats.items()
                if not any(s in k for s in ("tim", "seconds", "nodes", "blocks", "tiles", "particles", "mesh_"))
            }
        )
        doc = (inspect.getdoc(fn) or "").split("\n\n")[0].replace("\n", " ")
        if name == "ours":
            import hashlib

            from o3d_fluidsurf.model.checkpoints import default_model_path

            model = default_model_path()
            if model.is_file():
                stats["model"] = (
                    f"{model.relative_to(ROOT)} (sha256 {hashlib.sha256(model.read_bytes()).hexdigest()[:12]})"
                )
        out[name] = {"defaults": sig, "stats": C.jsonable(stats), "doc": doc, "module": fn.__module__}
    return out


def _fmt_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k}={_fmt_value(x)}" for k, x in v.items())
    return str(v)


def _series(rows: Sequence[dict[str, Any]], key: str) -> np.ndarray:
    return np.array([np.nan if r.get(key) is None else r[key] for r in rows], dtype=np.float64)


def write_report(
    out: Path, md: Path, size: str, methods: Sequence[str] | None, results: dict[str, Any], timings: dict[str, Any]
) -> Path:
    """Write the markdown report from the experiments' summaries."""
    md_dir = md.parent
    md_dir.mkdir(parents=True, exist_ok=True)
    machine = C.machine_info()
    params = _probe_parameters(methods)
    C.write_json(out / "report.json", {"machine": machine, "size": size, "parameters": params, "timings": timings})
    cmd_all = f"python -m pipelines.evaluation.report --size {size}" + (
        f" --methods {','.join(methods)}" if methods else ""
    )
    L: list[str] = []
    L.append("# Evaluation results\n")
    L.append(
        f"Every number, table and picture below was produced by `{cmd_all}` (from the repository root; it "
        f"writes `{os.path.relpath(md, ROOT)}` and the raw numbers, plots and pictures under "
        f"`{os.path.relpath(out, ROOT)}/`). Size **{size}**. Each experiment is also a script of its own "
        "(`python -m pipelines.evaluation.<module> --size … --out …`, command given per section); "
        "per-method results are cached in the experiment's folder and reused when the configuration is "
        "unchanged, `--force` recomputes.\n"
    )
    L.append(
        f"**Machine.** {machine['cpu']}, {machine['cores']} cores, {machine['platform']}; Python "
        f"{machine['python']}, torch {machine['torch']}, numpy {machine['numpy']}; report written "
        f"{machine['date']}. The machine is shared with other jobs: run times are indicative only. "
        "Every process ran with one thread for torch, numba and BLAS (splashsurf uses its own thread pool).\n"
    )
    tt = sum(v.get("seconds", 0.0) for k, v in timings.items() if k in results)
    L.append(
        "Wall time of each experiment (the run that computed it): "
        + ", ".join(f"{k} {timings[k]['seconds'] / 60:.1f} min" for k in results if k in timings)
        + f"; total {tt / 60:.1f} min.\n"
    )

    L.append("## Methods and parameters\n")
    L.append(
        "All methods produce φ (negative inside) on the same nodes `N·h`; `h` is the output spacing. "
        "**ours** runs the CNN on feature cells `Δx = 2h` with resolution doubling (docs/method.md §5), the others "
        "work directly at `h` (paper §4: ours at Δx = 1/100 with doubling against the others at 1/200). "
        "Synthetic scenes are Poisson-disk volume samples (`training.sampling.sample_particles`, tiled, "
        "jittered, outermost particles 0.25Δx inside the analytic surface — the training data's "
        "convention) at `ppc` particles per cell `Δx³`; every method is told the nominal spacing "
        "`Δp = (Δx³/ppc)^(1/3)` as `particle_spacing`. Meshes are `FluidSurface.to_mesh()` (marching "
        "cubes at iso 0 unless said otherwise).\n"
    )
    L.append(
        "Distances compare methods whose φ is not a distance (the colour-field methods) through "
        "`d = φ/‖∇φ‖`, with a central difference of one cell `h` on the trilinear φ; where a method has "
        f"no surface within its band (‖∇φ‖ = 0) `|d|` is capped at {C.DISTANCE_CAP_H:g}h.\n"
    )
    rows = []
    for name, p in params.items():
        rows.append(
            [
                f"**{name}**",
                p["doc"],
                f"`{p['module']}`",
                _fmt_value(p["defaults"]) or "—",
                _fmt_value(p["stats"]) or "—",
            ]
        )
    L.append(
        _table(
            [
                "method",
                "what",
                "module",
                "keyword defaults (all runs use them)",
                "settings reported by the method (probe: ball r = 0.1, h = 0.01, 2 ppc)",
            ],
            rows,
        )
    )

    closing: dict[str, Any] = {}
    for name, summary in results.items():
        part = _Part(out / name, md_dir, size, _command(EXPERIMENTS[name], size, out, methods), closing)
        heading, section = _SECTIONS[name]
        L.append(f"## {heading}\n")
        L.extend(section(summary, part))
    fails = _failures(results, list(params))
    if fails:
        L.append("## Failed reconstructions\n")
        L.append(
            "A method that raised is recorded with its error and left out of that frame's or scene's numbers "
            "(means are over the reconstructions that succeeded):\n"
        )
        L.append(
            _table(
                ["experiment", "method", "reconstructions", "error"], [[e, m, n, f"`{msg}`"] for e, m, msg, n in fails]
            )
        )
    L.extend(_closing(closing, out, md_dir))
    text = "\n".join(L) + "\n"
    from o3d_fluidsurf.formats.atomic import write_atomic

    write_atomic(md, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    return md


def _command(module: str, size: str, out: Path, methods: Sequence[str] | None) -> str:
    m = f" --methods {','.join(methods)}" if methods else ""
    return f"python -m pipelines.evaluation.{module} --size {size} --out {os.path.relpath(out, ROOT)}{m}"


def _cfg_line(cfg: dict[str, Any]) -> str:
    return "Parameters: " + ", ".join(f"`{k}` = {_fmt_value(v)}" for k, v in cfg.items()) + "."


def _section_intro(text: str, s: dict[str, Any] | None = None, note: str = "") -> list[str]:
    """A section's first paragraphs: what it measures, then the parameters of its summary ``s``
    (:func:`_cfg_line`, ``note`` after them; none without ``s``)."""
    return [text] + ([] if s is None else [_cfg_line(s["config"]) + note + "\n"])


@dataclass(frozen=True)
class _Part:
    """What one section reads besides its experiment's summary."""

    d: Path  # the experiment's folder (``<out>/<experiment>``)
    md_dir: Path  # the report's folder: pictures are linked relative to it
    size: str
    command: str  # the experiment's own command line (:func:`_command`)
    closing: dict[str, Any]  # what the section leaves for the closing note


def _section_tail(at: _Part, pictures: Sequence[tuple[str, str]], note: str = "") -> list[str]:
    """A section's last lines: its pictures, its raw numbers and the command that made them.

    ``pictures``: ``(file in at.d, alt text)``, the first shown always, the others where
    they exist; the raw numbers are ``<experiment>.csv`` in ``at.d``, ``note`` said after its name.
    """
    (first, alt), rest = pictures[0], pictures[1:]
    lines = [_img(at.md_dir, at.d / first, alt) + "\n"]
    lines += [_img(at.md_dir, at.d / name, text) + "\n" for name, text in rest if (at.d / name).is_file()]
    lines.append(f"Raw numbers: `{os.path.relpath(at.d / f'{at.d.name}.csv', ROOT)}`{note}. Command: `{at.command}`\n")
    return lines


def _section_enright(s: dict[str, Any], at: _Part) -> list[str]:
    from pipelines.evaluation import enright as E

    cfg = s["config"]
    frames = E.frame_list(cfg)
    L = _section_intro(
        "Volume particles (2 per cell Δx = 2h) and surface markers of a sphere (r = 0.15 at (0.35, 0.35, 0.35)) "
        "and of a bumpy sphere (same centre and mean radius, bumps of ±10 % of l = 3, 4 harmonics) are advected "
        f"with SSP-RK3 (Δt = {E.FRAME_DT:g} s) through Enright's field with T = {E.PERIOD:g} s (docs/method.md §10); at "
        "each evaluated frame every method reconstructs from the volume particles only. **Metric:** "
        "`E = (1/N) Σ |φ(x_i) − c| / ‖∇φ(x_i)‖` over the N markers, in units of h, where `c` is the "
        "method's iso offset that minimises E at t = 0 (the weighted median of φ at the markers, weights "
        "1/‖∇φ‖) and is then kept for the whole run; each term is capped at "
        f"{C.DISTANCE_CAP_H:g}h.\n",
        s,
        f" Frames evaluated: every {cfg['stride']}th 0.01 s frame up to t = {cfg['t_end']:g} "
        f"({len(frames)} frames, t = {', '.join(f'{f * E.FRAME_DT:g}' for f in frames)})"
        + (
            " — a reduction from the paper's every frame, for run time on this 2-core machine."
            if at.size == "full"
            else "."
        ),
    )
    rows = []
    table: dict[str, dict[str, Any]] = {}
    for shape, per in s["shapes"].items():
        for m, res in per.items():
            e = _series(res["rows"], "E_h")
            capped = _series(res["rows"], "capped")
            t = np.array([r["t"] for r in res["rows"]])
            first_half = e[t <= E.PERIOD / 2 + 1e-9]
            rows.append(
                [
                    E.SHAPE_TITLES[shape],
                    m,
                    _f(res.get("E0_uncalibrated_h")),
                    _f(e[0]),
                    _f(res.get("offset_h"), "+.3f"),
                    _f(np.nanmean(first_half)),
                    _f(res.get("E_mean_h")),
                    _f(res.get("E_max_h")),
                    _f(float(np.nanmax(capped)) * 100 if np.isfinite(capped).any() else None, ".1f"),
                    res.get("particles"),
                    _f(res.get("seconds_total", 0.0) / max(len(res["rows"]), 1), ".1f"),
                    res.get("failed_frames", 0),
                ]
            )
            table.setdefault(m, {})[shape] = res.get("E_mean_h")
    at.closing["enright"] = table
    L.append(
        _table(
            [
                "shape",
                "method",
                "E(t=0) uncalibrated / h",
                "E(t=0) calibrated / h",
                "offset c / h",
                "mean E, t ≤ T/2",
                "mean E, all frames",
                "max E",
                "max % markers capped",
                "particles",
                "s / frame",
                "failed frames",
            ],
            rows,
        )
    )
    pictures = [("enright_E.png", "Enright error over time")]
    pictures += [(f"{shape}_meshes.png", f"Enright {shape} meshes") for shape in s["shapes"]]
    return L + _section_tail(at, pictures, " (per frame), per-method JSON in the same folder")


def _section_density(s: dict[str, Any], at: _Part) -> list[str]:
    L = _section_intro(
        "A blobby sphere (R = 0.15, lobes of ±15 % of l = 2, 3 harmonics) is sampled at 1, 2, 4, 8, 16 particles "
        "per cell Δx = 2h and meshed (iso 0) by each method. **Metrics:** the signed distance d of the vertices "
        "of the mesh's largest connected piece (the outer surface; other pieces are counted in the last table) "
        "to the analytic surface gives the deviation (mean = bias, RMS); the **roughness** is the RMS "
        "residual of d after a least-squares fit by polynomials of degree ≤ 6 in the direction from the centre "
        "(all harmonics l ≤ 6, wavelengths ≳ 2πR/6), i.e. the bumpiness with offsets, shrinkage and smoothed "
        "lobes removed; normal error is the RMS angle between mesh and analytic normals.\n",
        s,
    )
    ppcs = s["config"]["ppcs"]
    for key, title in (
        ("roughness_h", "Roughness / h"),
        ("rms_h", "RMS distance to the analytic surface / h"),
        ("bias_h", "Mean signed distance (bias) / h"),
        ("normal_deg", "RMS normal error (degrees)"),
        ("volume_rel", "Volume error (mesh / analytic − 1, %)"),
        ("extra_pieces", "Extra mesh pieces besides the outer surface (interior bubbles, specks)"),
    ):
        rows = []
        for m, res in s["methods"].items():
            vals = {r["ppc"]: r.get(key) for r in res["rows"]}
            scale = 100.0 if key == "volume_rel" else 1.0
            fmt = "+.2f" if key in ("bias_h", "volume_rel") else ("d" if key == "extra_pieces" else ".3f")
            rows.append(
                [m]
                + [
                    _f(None if vals.get(p) is None else (vals[p] * scale if scale != 1.0 else vals[p]), fmt)
                    for p in ppcs
                ]
            )
            if key == "roughness_h":
                at.closing.setdefault("roughness", {})[m] = vals
        L.append(f"**{title}**\n")
        L.append(_table(["method"] + [f"{p:g} ppc" for p in ppcs], rows))
    at.closing["roughness_ppcs"] = ppcs
    return L + _section_tail(at, [("density.png", "density sweep"), ("density_meshes.png", "density sweep meshes")])


def _section_rigid(s: dict[str, Any], at: _Part) -> list[str]:
    from pipelines.evaluation import rigid_motion as R

    L = _section_intro(
        "The particles of a bumpy sphere (R = 0.15) move rigidly, by "
        f"{R.CASES['translate']['translation_dx']} Δx per frame (translation) or by "
        f"{R.CASES['rotate']['degrees']:g}° per frame about the axis {R.ROTATION_AXIS} through the centre "
        "(rotation), and every frame is reconstructed independently. **Metric:** reference points fixed on "
        "the analytic surface are carried by the same motion; the temporal change of frame k is the RMS over "
        "them of `d_k − d_{k−1}` (`d = φ/‖∇φ‖`), i.e. the change of φ once the motion is undone (0 for a "
        "reconstruction that moves exactly with the particles). The volume drift is the mesh volume relative "
        "to frame 0.\n",
        s,
    )
    rows = []
    for case, per in s["cases"].items():
        for m, res in per.items():
            dr = _series(res["rows"], "volume_drift")
            rows.append(
                [
                    case,
                    m,
                    _f(res.get("change_mean_h"), ".4f"),
                    _f(res.get("change_max_h"), ".3f"),
                    _f(res.get("drift_max_abs") * 100 if res.get("drift_max_abs") is not None else None, ".3f"),
                    _f(float(np.nanstd(dr)) * 100 if np.isfinite(dr).any() else None, ".3f"),
                ]
            )
            at.closing.setdefault("rigid", {}).setdefault(m, {})[case] = res.get("change_mean_h")
    L.append(
        _table(
            [
                "motion",
                "method",
                "mean RMS change / h",
                "max point change / h",
                "max |volume drift| (%)",
                "std of volume (%)",
            ],
            rows,
        )
    )
    at.closing["rigid_png"] = at.d / "rigid.png"
    return L + _section_tail(at, [("rigid.png", "temporal coherence"), ("rigid_meshes.png", "rigid meshes")])


def _section_merging(s: dict[str, Any], at: _Part) -> list[str]:
    from pipelines.evaluation import merging as M

    cfg = s["config"]
    L = _section_intro(
        f"A line of {cfg['line_particles']} equally spaced particles and a plane of {cfg['plane_particles']} "
        f"uniformly random particles contract about their centre, the mean spacing going linearly from "
        f"{M.SPACING_START_DX:g}Δx to {M.SPACING_END_DX:g}Δx over {cfg['frames']} frames (Δx = 2h); every "
        "method is given the fixed `particle_spacing` of 2 ppc. **Metrics:** the number of 6-connected "
        "components of the nodes with φ < 0 per frame — merging is monotonic when it never increases; on the "
        "last frame, the filament's diameter (rays from the line every h/2 in "
        f"{cfg['rays']} directions) and the sheet's thickness (rays up and down every h/2), each with its "
        "coefficient of variation (std/mean) over the middle 60 %, the largest diameter near the line's ends "
        "relative to the middle's (end bulge), and the fraction of the sheet's middle that is a hole.\n",
        s,
    )
    rows = []
    for m in s["cases"]["line"]:
        ln, pl = s["cases"]["line"][m], s["cases"]["plane"][m]
        fl, fp = ln.get("final") or {}, pl.get("final") or {}
        rows.append(
            [
                m,
                "yes" if ln["monotonic"] else f"no ({ln['increases']} increases)",
                "yes" if pl["monotonic"] else f"no ({pl['increases']} increases)",
                f"{ln['components'][0]} → {ln['components'][-1]}",
                f"{pl['components'][0]} → {pl['components'][-1]}",
                _f(fl.get("diameter_h"), ".2f"),
                _f(fl.get("diameter_cv"), ".3f"),
                _f(fl.get("end_bulge"), ".2f"),
                _f(fp.get("thickness_h"), ".2f"),
                _f(fp.get("thickness_cv"), ".3f"),
                _f(fp.get("holes") * 100 if fp.get("holes") is not None else None, ".1f"),
            ]
        )
    L.append(
        _table(
            [
                "method",
                "line monotonic",
                "plane monotonic",
                "line components",
                "plane components",
                "line diameter / h",
                "diameter CV",
                "end bulge",
                "sheet thickness / h",
                "thickness CV",
                "holes (%)",
            ],
            rows,
        )
    )
    L.append("Components per frame:\n")
    crow = [
        [case, m, " ".join("—" if c is None else str(c) for c in res["components"])]
        for case, per in s["cases"].items()
        for m, res in per.items()
    ]
    L.append(_table(["case", "method", "components, first → last frame"], crow))
    return L + _section_tail(at, [("merging.png", "components per frame"), ("merging_meshes.png", "merging meshes")])


def _section_sharp(s: dict[str, Any], at: _Part) -> list[str]:
    from pipelines.evaluation import sharp_edges as S

    L = _section_intro(
        "A box (half extents 0.14, 0.10, 0.07) and a capped cylinder (r = 0.09, half height 0.11), both turned by "
        "a generic rotation, are sampled at 2 ppc and meshed (iso 0). **Metric:** the exact signed distance of "
        f"the vertices of the mesh's largest piece to the solid, averaged separately over vertices within {S.EDGE_WIDTH_DX:g}Δx of two "
        "faces (edges, corners, the cylinder's rims) and over the rest (faces); the **edge bulge** is the edge "
        "mean minus the face mean, so each method's global offset cancels: > 0 the surface swells outward at "
        "the edges, < 0 it rounds them off.\n",
        s,
    )
    rows = []
    for m, res in s["methods"].items():
        rows.append(
            [m]
            + [
                _f(res[sol].get(k), "+.3f")
                for sol in S.SOLIDS
                for k in ("face_mean_h", "edge_mean_h", "bulge_h", "edge_max_h")
            ]
        )
    L.append(
        _table(
            ["method"]
            + [
                f"{sol} {k}"
                for sol in S.SOLIDS
                for k in ("face mean / h", "edge mean / h", "bulge / h", "edge max / h")
            ],
            rows,
        )
    )
    extra = {m: [res[sol].get("extra_pieces") for sol in S.SOLIDS] for m, res in s["methods"].items()}
    if any(v for vals in extra.values() for v in vals):
        L.append(
            "Extra mesh pieces (not measured): "
            + "; ".join(
                f"{m} " + ", ".join(f"{sol} {v}" for sol, v in zip(S.SOLIDS, vals)) for m, vals in extra.items()
            )
            + ".\n"
        )
    return L + _section_tail(at, [("sharp_sections.png", "sections"), ("sharp_meshes.png", "sharp meshes")])


def _section_real(s: dict[str, Any], at: _Part) -> list[str]:
    L = _section_intro(
        "Each frame is reconstructed at h = Δx/2 with Δx the cell holding about 2 particles "
        "(`suggest_voxel_size`). **Metric:** mesh volume (iso 0) divided by the particle volume `N·Δx³/2`, the "
        "volume per particle from the same 32-nearest-neighbour density estimate (so 1 is the volume the "
        "particles represent).\n",
    )
    per = s["methods"]
    names = list(per)
    frames = [r["frame"] for r in next(iter(per.values()))["rows"]]
    rows = []
    for i, f in enumerate(frames):
        r0 = per[names[0]]["rows"][i]
        rows.append(
            [f, r0["particles"], _f(r0["h"], ".4g")] + [_f(per[m]["rows"][i].get("volume_ratio")) for m in names]
        )
    L.append(_table(["frame", "particles", "h"] + [f"{m} V/V_p" for m in names], rows))
    # Which method's volume is closest to the particles' on each frame (free particles left out:
    # scattered particles have no volume of a fluid body to match).
    closest: dict[str, int] = {m: 0 for m in names}
    counted = 0
    for i, f in enumerate(frames):
        if f.startswith("free_particles"):
            continue
        errs = {
            m: abs(math.log(per[m]["rows"][i]["volume_ratio"]))
            for m in names
            if (per[m]["rows"][i].get("volume_ratio") or 0) > 0
        }
        if errs:
            closest[min(errs, key=errs.get)] += 1
            counted += 1
    at.closing["real_closest"] = (closest, counted)
    L.append(
        "Volume closest to the particle volume (|log V/V_p| smallest; free particles left out): "
        + ", ".join(f"{m} on {k} of {counted} frames" for m, k in closest.items() if k)
        + ".\n"
    )
    trow = [[m, _f(float(np.nansum(_series(per[m]["rows"], "seconds"))), ".1f")] for m in names]
    L.append(_table(["method", "total reconstruction time (s)"], trow))
    pictures = [("real_volume.png", "volume ratios")] + [
        (f"{pic.split('.')[0]}.png", pic) for pic in s["config"]["pictures"]
    ]
    return L + _section_tail(at, pictures)


#: Each experiment's section: its heading and what writes the rest.
_SECTIONS: dict[str, tuple[str, Callable[[dict[str, Any], _Part], list[str]]]] = {
    "enright": ("1. Enright test (sphere and bumpy sphere)", _section_enright),
    "density": ("2. Sampling-density sweep (blobby sphere)", _section_density),
    "rigid": ("3. Rigid translation and rotation (temporal coherence)", _section_rigid),
    "merging": ("4. Merging line and plane of particles", _section_merging),
    "sharp": ("5. Sharp-edged solids (box and cylinder)", _section_sharp),
    "real": ("6. Real frames (SPlisHSPlasH, from splashsurf's test data)", _section_real),
}


def _rank_sentence(values: dict[str, Any], what: str, lower_better: bool = True) -> str | None:
    """ "ours ranks k of n on <what> (best: m, v)" from ``{method: value}``."""
    vals = {m: v for m, v in values.items() if v is not None and math.isfinite(v)}
    if "ours" not in vals or len(vals) < 2:
        return None
    order = sorted(vals, key=lambda m: vals[m] if lower_better else -vals[m])
    k = order.index("ours") + 1
    best = order[0] if order[0] != "ours" else order[1]
    rel = "best" if k == 1 else f"{k} of {len(order)}"
    cmp = "next" if k == 1 else "best"
    return f"{what}: ours {vals['ours']:.3g} ({rel}; {cmp}: {best} {vals[best]:.3g})"


def _failures(results: dict[str, Any], methods: Sequence[str]) -> list[tuple[str, str, str, int]]:
    """``(experiment, method, first error message, count)`` of every failed reconstruction."""
    found: dict[tuple[str, str, str], int] = {}

    def walk(obj: Any, exp: str, method: str | None) -> None:
        if isinstance(obj, dict):
            if obj.get("error"):
                key = (exp, method or "?", str(obj["error"]))
                found[key] = found.get(key, 0) + 1
            for k, v in obj.items():
                walk(v, exp, k if k in methods else method)
        elif isinstance(obj, list):
            for v in obj:
                walk(v, exp, method)

    for exp, summary in results.items():
        walk(summary, exp, None)
    return [(e, m, msg, n) for (e, m, msg), n in found.items()]


def _closing(c: dict[str, Any], out: Path, md_dir: Path) -> list[str]:
    L = ["## Closing note\n"]
    facts = []
    if "enright" in c:
        shapes = list(dict.fromkeys(s for v in c["enright"].values() for s in v))
        rows = [[m] + [_f(v.get(s)) for s in shapes] for m, v in c["enright"].items()]
        L.append("**Enright mean E / h** (all evaluated frames, calibrated offset):\n")
        L.append(_table(["method"] + shapes, rows))
        for s in shapes:
            facts.append(_rank_sentence({m: v.get(s) for m, v in c["enright"].items()}, f"Enright mean E ({s})"))
    if "roughness" in c:
        ppcs = c["roughness_ppcs"]
        rows = [[m] + [_f(v.get(p)) for p in ppcs] for m, v in c["roughness"].items()]
        L.append(
            "**Roughness / h of the blobby sphere vs. particles per cell** (RMS residual after the degree-6 fit):\n"
        )
        L.append(_table(["method"] + [f"{p:g} ppc" for p in ppcs], rows))
        for p in ppcs:
            facts.append(_rank_sentence({m: v.get(p) for m, v in c["roughness"].items()}, f"roughness at {p:g} ppc"))
    if "rigid" in c:
        L.append("**Temporal coherence** (frame-to-frame change of φ/‖∇φ‖ on the moving body, and volume drift):\n")
        L.append(_img(md_dir, c["rigid_png"], "temporal coherence") + "\n")
        for case in ("translate", "rotate"):
            facts.append(_rank_sentence({m: v.get(case) for m, v in c["rigid"].items()}, f"temporal change ({case})"))
    if "real_closest" in c:
        closest, counted = c["real_closest"]
        if "ours" in closest and counted:
            best = max(closest, key=closest.get)
            facts.append(
                f"real frames, volume closest to the particles': ours on {closest['ours']} of {counted} frames"
                + ("" if best == "ours" else f" ({best} on {closest[best]})")
            )
    facts = [f for f in facts if f]
    if facts:
        L.append("Where ours stands (computed from the tables above; lower is better for E, roughness and change):\n")
        L.extend(f"- {f}" for f in facts)
        L.append("")
    if out.resolve() == DEFAULT_OUT["full"].resolve():
        from pipelines.evaluation import family

        # the model family table (--models, docs/results/models.md), kept across regenerations
        section = family.results_section(Path(md_dir))
        if section:
            L.append(section)
        from pipelines.evaluation import smoothing

        # the smoothing table (python -m pipelines.evaluation.smoothing --docs), kept across regenerations
        section = smoothing.results_section()
        if section:
            L.append(section)
    note = DEFAULT_OUT["full"] / "note.md"
    if note.is_file() and out.resolve() == DEFAULT_OUT["full"].resolve():
        L.append(note.read_text(encoding="utf-8").strip() + "\n")
    return L


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=C.SIZES, default="quick")
    ap.add_argument("--out", type=Path, default=None, help="experiment folders (default per size)")
    ap.add_argument("--md", type=Path, default=None, help="report file (default per size)")
    ap.add_argument(
        "--methods",
        type=lambda s: [m for m in s.split(",") if m],
        default=None,
        help="comma-separated subset of o3d_fluidsurf.baselines.METHODS (default: all)",
    )
    ap.add_argument(
        "--only",
        type=lambda s: [m for m in s.split(",") if m],
        default=None,
        help=f"comma-separated experiments of {list(EXPERIMENTS)} (default: all)",
    )
    ap.add_argument("--force", action="store_true", help="recompute results that are cached")
    ap.add_argument(
        "--models",
        type=lambda s: [m for m in s.split(",") if m],
        default=None,
        help="comma-separated models (shipped names or model files): write the model family table instead "
        "(pipelines/evaluation/family.py; --methods are then the baselines beside them, default "
        "splashsurf,zhu_bridson; default --out out/models_<size>, --md <out>/family.md)",
    )
    a = ap.parse_args(argv)
    if a.models is not None:
        return _family_main(a)
    out = (a.out or DEFAULT_OUT[a.size]).resolve()
    md = (a.md or (DEFAULT_MD[a.size] if a.out is None else out / "results.md")).resolve()
    C.set_single_thread()
    t0 = time.perf_counter()
    r = run_all(out, a.size, a.methods, a.only, a.force)
    path = write_report(out, md, a.size, a.methods, r["results"], r["timings"])
    print(f"report: {path} ({time.perf_counter() - t0:.0f} s)")
    return 0


def _family_main(a: argparse.Namespace) -> int:
    """``--models``: the family table (one row per model) instead of the per-method report."""
    from pipelines.evaluation import family

    out = (a.out or ROOT / "out" / f"models_{a.size}").resolve()
    md = (a.md or out / "family.md").resolve()
    C.set_single_thread()
    t0 = time.perf_counter()
    baselines = a.methods if a.methods is not None else list(family.BASELINES)
    s = family.run(out, a.size, a.models, baselines, a.force)
    cmd = f"python -m pipelines.evaluation.report --size {a.size} --models {','.join(a.models)}"
    if a.methods is not None:
        cmd += f" --methods {','.join(a.methods)}"
    if a.out is not None:
        cmd += f" --out {os.path.relpath(out, ROOT)}"
    if a.md is not None:
        cmd += f" --md {os.path.relpath(md, ROOT)}"
    family.write_markdown(s, md, cmd, out / "family")
    print(f"model table: {md} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
