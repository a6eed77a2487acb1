"""Issue #25's measurements of a model: line and plane join spacing, isolated droplet volume, collision pieces.

For each model (a shipped name or a model file) and splashsurf / Zhu–Bridson beside them:

* **line join spacing** (Δx), for the models: where φ at the midpoint of the line's two
  middle particles changes sign (``pipelines.investigations.line_features.midpoint_phi``,
  the measure of the model card's line table; the target's join is 2Δx, the issue's gate
  2.0 ± 0.3Δx): φ at the spacings of :data:`SCAN`, then ``--bisect`` bisections of the
  largest sign change;
* **join spacing** (Δx) of the line and the plane of the merging experiment
  (``pipelines.evaluation.merging.scene``, quick size: h = 1/80, 2 ppc), for every method:
  the number of 6-connected components of ``φ < 0`` at the spacings of :data:`SCAN`
  (largest first), bisected ``--bisect`` times between the last spacing with more than one
  component and the first with one (a speck anywhere keeps it above one: "—");
* **isolated droplet**: one particle at Δx = 0.02, the volume of its mesh over the volume
  the particle carries at 2 ppc (Δx³/2; a sphere of radius Δx is 8.4×), and its equivalent radius;
* **collision frame**: pieces and handles of the mesh of the double dam break at the
  collision (``pipelines.evaluation.family.collision_topology``; the gate: ≥ 3 pieces).

The spray topology of the 200 K dam break is ``pipelines.investigations.spray_topology``'s.

    python -m pipelines.investigations.spray_member --models onepass-reference,path/to/model.pt [--md out.md]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.investigations.output import emit_markdown

#: Spacings (Δx) scanned for the join, largest first.
SCAN = (4.0, 3.5, 3.0, 2.75, 2.5, 2.25, 2.0, 1.75, 1.5, 1.25, 1.0)
BASELINES = ("splashsurf", "zhu_bridson")


def components(method: Any, case: str, spacing_dx: float) -> int | None:
    """6-connected components of ``φ < 0`` of ``case`` ("line" or "plane") at a mean spacing of ``spacing_dx``."""
    from pipelines.evaluation import common as C
    from pipelines.evaluation import merging as M

    cfg = M.CONFIGS["quick"]
    h = cfg["h"]
    run = C.run_method(method, M.scene(case, spacing_dx * 2.0 * h, cfg), h, C.nominal_spacing(2.0 * h, cfg["ppc"]))
    return None if run.surface is None else C.inside_components(run.surface)


def join_spacing(method: Any, case: str, bisect: int) -> dict[str, Any]:
    """The spacing (Δx) where ``case`` becomes one component: ``{"spacing_dx", "half_width_dx", "scan"}``."""
    scan = [(s, components(method, case, s)) for s in SCAN]
    first = next((k for k, (_, c) in enumerate(scan) if c == 1), None)
    if first is None or first == 0:
        return {"spacing_dx": None, "half_width_dx": None, "scan": scan}
    lo, hi = scan[first][0], scan[first - 1][0]  # one piece at lo, more at hi
    for _ in range(bisect):
        mid = 0.5 * (lo + hi)
        if components(method, case, mid) == 1:
            lo = mid
        else:
            hi = mid
    return {"spacing_dx": 0.5 * (lo + hi), "half_width_dx": 0.5 * (hi - lo), "scan": scan}


def midpoint_join(model: str, bisect: int) -> dict[str, Any]:
    """The largest spacing (Δx) where φ at the line's midpoint changes sign: ``{"spacing_dx", "half_width_dx", "scan"}``."""
    from pipelines.investigations.line_features import midpoint_phi

    scan = [(s, midpoint_phi(model, s)) for s in SCAN]
    first = next((k for k, (_, v) in enumerate(scan) if v < 0.0), None)
    if first is None or first == 0:
        return {"spacing_dx": None, "half_width_dx": None, "scan": scan}
    lo, hi = scan[first][0], scan[first - 1][0]  # joined (φ < 0) at lo, not at hi
    for _ in range(bisect):
        mid = 0.5 * (lo + hi)
        if midpoint_phi(model, mid) < 0.0:
            lo = mid
        else:
            hi = mid
    return {"spacing_dx": 0.5 * (lo + hi), "half_width_dx": 0.5 * (hi - lo), "scan": scan}


def droplet(method: Any, dx: float = 0.02) -> dict[str, float | None]:
    """One particle: its mesh's volume over Δx³/2 (the volume it carries at 2 ppc) and its equivalent radius (Δx)."""
    from pipelines.evaluation import common as C

    x = np.array([[0.5 + 0.0031, 0.5 + 0.0017, 0.5 + 0.0023]])
    run = C.run_method(method, x, dx / 2.0, C.nominal_spacing(dx, 2.0))
    if run.surface is None:
        return {"volume_ratio": None, "radius_dx": None}
    vol = C.mesh_volume(run.surface.to_mesh())
    return {"volume_ratio": vol / (dx**3 / 2.0), "radius_dx": (3.0 * vol / (4.0 * math.pi)) ** (1 / 3) / dx}


def measure(models: list[str], baselines: list[str], bisect: int) -> list[dict[str, Any]]:
    """One row per method: line and plane join spacing, droplet volume and radius, collision pieces and handles."""
    from pipelines.evaluation import common as C
    from pipelines.evaluation.family import collision_topology

    labels = C.register_models(models)
    files = dict(zip(labels, models))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, fn in C.select_methods([*labels, *baselines]).items():
            row: dict[str, Any] = {"method": name}
            row["midpoint"] = midpoint_join(files[name], bisect) if name in files else None
            for case in ("line", "plane"):
                row[case] = join_spacing(fn, case, bisect)
            row.update(droplet(fn))
            col = collision_topology(fn, name, Path(tmp))
            row["collision_pieces"], row["collision_handles"] = col["pieces"], col["handles"]
            print(row, flush=True)
            rows.append(row)
    return rows


def _f(v: Any, fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def markdown(rows: list[dict[str, Any]]) -> str:
    L = ["| method | line joins at (Δx): midpoint φ | line: one component | plane: one component "]
    L[0] += "| droplet volume / particle volume | droplet radius (Δx) | collision pieces | collision handles |"
    L.append("|---|---|---|---|---|---|---|---|")
    for r in rows:
        line, plane, mid = r["line"], r["plane"], r["midpoint"] or {"spacing_dx": None, "half_width_dx": None}
        L.append(
            f"| {r['method']} | {_f(mid['spacing_dx'], '.2f')} ± {_f(mid['half_width_dx'], '.2f')} "
            f"| {_f(line['spacing_dx'], '.2f')} ± {_f(line['half_width_dx'], '.2f')} "
            f"| {_f(plane['spacing_dx'], '.2f')} ± {_f(plane['half_width_dx'], '.2f')} "
            f"| {_f(r['volume_ratio'], '.2f')} | {_f(r['radius_dx'], '.2f')} "
            f"| {_f(r['collision_pieces'], 'd')} | {_f(r['collision_handles'], 'd')} |"
        )
    return "\n".join(L) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--models", default="onepass-reference")
    ap.add_argument("--baselines", default=",".join(BASELINES))
    ap.add_argument("--bisect", type=int, default=3)
    ap.add_argument("--md", type=Path, default=None, help="also write the table here")
    a = ap.parse_args(argv)
    from pipelines.evaluation import common as C

    C.set_single_thread()
    rows = measure([m for m in a.models.split(",") if m], [b for b in a.baselines.split(",") if b], a.bisect)
    return emit_markdown(markdown(rows), a.md)


if __name__ == "__main__":
    sys.exit(main())
