"""Spray on the benchmark's synthetic dam break: pieces, handles and area of each method's mesh.

Issue #16 reports that ours joins a splash's droplets into one webbed membrane. On the
dam break of ``pipelines/benchmarks/scenes.py`` (a block of fluid with a splash of
loose particles), a webbed spray shows as few pieces, many handles (holes, from the
Euler characteristic) and a large area; separate droplets as many small pieces.

    python -m pipelines.investigations.spray_topology [--particles 200000] [--models v1,v2-ft] [--md out.md]
        [--picture out.png]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from pipelines.investigations.output import emit_markdown

BASELINES = ("splashsurf", "zhu_bridson")


def measure(
    particles: int, models: list[str], baselines: list[str], picture: Path | None = None
) -> list[dict[str, object]]:
    """One row per method: pieces, handles, area, volume, vertices, seconds (and its picture in a grid)."""
    from pipelines.benchmarks.scenes import SPACING, dam_break_scene
    from pipelines.evaluation import common as C

    points, dx = dam_break_scene(particles)
    labels = C.register_models(models)
    methods = C.select_methods([*labels, *baselines])
    rows = []
    panels: list[tuple[str, Path | None]] = []
    for name, fn in methods.items():
        t0 = time.perf_counter()
        run = C.run_method(fn, points, dx / 2.0, SPACING)
        if run.surface is None:
            rows.append({"method": name, "error": run.error})
            continue
        mesh = run.surface.to_mesh()
        topo = C.mesh_topology(mesh)
        if picture is not None:
            pic = C.render_panel(
                mesh,
                picture.parent / f"{picture.stem}_{name}.png",
                view=(20.0, -70.0),
                panel_px=420,
                max_triangles=150_000,
            )
            panels.append((f"{name}: {topo['pieces']} pieces, {topo['genus']} handles", pic))
        rows.append(
            {
                "method": name,
                "pieces": topo["pieces"],
                "handles": topo["genus"],
                "area": float(mesh.get_surface_area()),
                "volume": C.mesh_volume(mesh),
                "vertices": len(mesh.vertices),
                "seconds": time.perf_counter() - t0,
            }
        )
    if picture is not None and panels:
        C.compose_panels(
            [panels[i : i + 4] for i in range(0, len(panels), 4)],
            picture,
            panel_px=420,
            title=f"dam break, {len(points):,} particles",
        )
        for _, pic in panels:
            if pic is not None:
                pic.unlink(missing_ok=True)
    return rows


def markdown(rows: list[dict[str, object]], particles: int) -> str:
    L = [f"Dam break of {particles:,} requested particles (`pipelines.benchmarks.scenes.dam_break_scene`), h = Δx/2:\n"]
    L.append("| method | mesh pieces | handles | area | volume | vertices |")
    L.append("|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            L.append(f"| {r['method']} | failed: {r['error']} | | | | |")
        else:
            L.append(
                f"| {r['method']} | {r['pieces']:,} | {r['handles']} | {r['area']:.3f} | {r['volume']:.4f} | "
                f"{r['vertices']:,} |"
            )
    return "\n".join(L) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--particles", type=int, default=200_000)
    ap.add_argument("--models", default="v1,v2-ft,v2-half,v2-w12")
    ap.add_argument("--baselines", default=",".join(BASELINES))
    ap.add_argument("--md", type=Path, default=None, help="also write the table here")
    ap.add_argument("--picture", type=Path, default=None, help="a picture of every method's mesh")
    ap.add_argument(
        "--json",
        type=Path,
        default=None,
        help="also write the rows here (the family's issue-24 spray gate reads <out>/family/spray.json)",
    )
    a = ap.parse_args(argv)
    from pipelines.evaluation import common as C

    C.set_single_thread()
    rows = measure(
        a.particles, [m for m in a.models.split(",") if m], [b for b in a.baselines.split(",") if b], a.picture
    )
    if a.json is not None:
        C.write_json(a.json, {"particles": a.particles, "rows": rows})
    return emit_markdown(markdown(rows, a.particles), a.md)


if __name__ == "__main__":
    sys.exit(main())
