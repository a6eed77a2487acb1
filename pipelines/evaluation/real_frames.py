"""Real SPlisHSPlasH frames (``../shared/data/splashsurf/``): volume against particle volume.

Each frame is reconstructed by every method at ``h = Δx/2``, ``Δx`` being the cell that
holds about 2 particles (``o3d_fluidsurf.suggest_voxel_size``). The particle volume is
``N · Δx³ / 2`` — the volume per particle from the same 32-nearest-neighbour density
estimate — and each method's mesh volume (iso 0) is reported relative to it.

    python -m pipelines.evaluation.real_frames --size quick --out out/eval [--methods ours]
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import InputError

from . import common as C

__all__ = ["CONFIGS", "frame_paths", "main", "run"]

SHARED = C.ROOT.parent / "shared" / "data" / "splashsurf"
BUNDLED = C.ROOT / "tests" / "data"
PPC = 2.0

CONFIGS: dict[str, dict[str, Any]] = {
    "tiny": {"frames": ["fluid_250_particles.vtu"], "pictures": ["fluid_250_particles.vtu"]},
    "quick": {
        "frames": [
            "fluid_250_particles.vtu",
            "dam_break_frame_9_6859_particles.bgeo",
            "double_dam_break_frame_01_4732_particles.vtk",
        ],
        "pictures": ["dam_break_frame_9_6859_particles.bgeo"],
    },
    "full": {
        "frames": [
            "cube_2366_particles.vtk",
            "dam_break_frame_9_6859_particles.bgeo",
            "dam_break_frame_23_24389_particles.bgeo",
            "double_dam_break_frame_01_4732_particles.vtk",
            "double_dam_break_frame_26_4732_particles.vtk",
            "bunny_frame_14_7705_particles.vtk",
            "sailors_knot_19539_particles.vtk",
            "hilbert2_18856_particles.vtk",
            "octocat_32614_particles.bgeo",
            "free_particles_1000_particles.vtk",
        ],
        "pictures": [
            "dam_break_frame_23_24389_particles.bgeo",
            "double_dam_break_frame_26_4732_particles.vtk",
            "octocat_32614_particles.bgeo",
        ],
    },
}


def frame_paths(names: Sequence[str]) -> list[Path]:
    """Locate each frame in the shared data folder, else in the copies under ``tests/data``."""
    out = []
    for n in names:
        for d in (SHARED, BUNDLED):
            if (d / n).is_file():
                out.append(d / n)
                break
        else:
            raise InputError(f"frame {n!r} is neither in {SHARED} nor in {BUNDLED}")
    return out


def _stem(path: Path) -> str:
    return path.name.split(".")[0]


def _unit(name: str, method: Any, cfg: dict[str, Any], out: Path) -> dict[str, Any]:
    import o3d_fluidsurf as fs
    from o3d_fluidsurf.formats.particle_files import read_particles

    rows = []
    panels: dict[str, str | None] = {}
    for path in frame_paths(cfg["frames"]):
        x = read_particles(path)
        dx = fs.suggest_voxel_size(x, PPC)
        h = dx / 2.0
        v_particles = len(x) * dx**3 / PPC
        run = C.run_method(method, x, h, C.nominal_spacing(dx, PPC))
        row: dict[str, Any] = {
            "frame": _stem(path),
            "particles": len(x),
            "h": h,
            "particle_volume": v_particles,
            "volume": math.nan,
            "volume_ratio": math.nan,
            "watertight": None,
            "seconds": run.seconds,
            "error": run.error,
        }
        if run.surface is not None:
            mesh = run.surface.to_mesh()
            row["volume"] = C.mesh_volume(mesh)
            row["volume_ratio"] = row["volume"] / v_particles
            row["watertight"] = bool(mesh.is_watertight())
            if path.name in cfg["pictures"]:
                p = C.render_panel(
                    mesh,
                    out / "panels" / f"{_stem(path)}_{name}.png",
                    up="y",
                    view=(25.0, -60.0),
                    panel_px=320,
                    max_triangles=50_000,
                )
                panels[_stem(path)] = None if p is None else p.name
        rows.append(row)
        C.print_progress(f"  real {_stem(path):40s} {name:20s} V/Vp={row['volume_ratio']:.3f}", run)
    return {"rows": rows, "panels": panels}


def _plot(per: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(per)
    frames = [r["frame"] for r in next(iter(per.values()))["rows"]]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(frames) * max(1, len(names)) / 2), 4.2))
    w = 0.8 / max(len(names), 1)
    for i, name in enumerate(names):
        y = [np.nan if r["volume_ratio"] is None else r["volume_ratio"] for r in per[name]["rows"]]
        ax.bar(np.arange(len(frames)) + (i - (len(names) - 1) / 2) * w, y, width=w, label=name)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xticks(np.arange(len(frames)))
    ax.set_xticklabels([f.replace("_particles", "") for f in frames], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("mesh volume / particle volume")
    ax.set_title("Real frames: reconstructed volume relative to N·Δx³/2")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    return C.save_figure(fig, path, tight=True)


def run(out_dir: Path, size: str, methods: Sequence[str] | None = None, force: bool = False) -> dict[str, Any]:
    """Run (or reuse) every frame for every method; write ``real/`` tables, plot and pictures."""
    exp = C.start_experiment(CONFIGS, out_dir, "real", size, methods, force)
    per = C.method_units(exp, _unit, {"ppc": PPC})
    rows = [{"method": m, **r} for m, res in per.items() for r in res["rows"]]
    C.write_csv(exp.out / "real.csv", rows)
    _plot(per, exp.out / "real_volume.png")
    for pic in exp.cfg["pictures"]:
        stem = pic.split(".")[0]
        cells = [(m, C.panel_file(exp.out, res["panels"].get(stem))) for m, res in per.items()]
        C.compose_panels(
            [cells[i : i + 3] for i in range(0, len(cells), 3)], exp.out / f"{stem}.png", title=stem, panel_px=320
        )
    return C.finish_experiment(exp, "methods", per)


def main(argv: list[str] | None = None) -> int:
    return C.experiment_main(run, __doc__, argv)[0]


if __name__ == "__main__":
    sys.exit(main())
