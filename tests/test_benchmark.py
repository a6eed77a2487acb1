"""pipelines/benchmarks/benchmark.py: the network FLOP count, the scene, the splashsurf set-up, a small run, the doc."""

from __future__ import annotations

import copy
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from o3d_fluidsurf import FluidSDFNet, ReconstructionParams
from o3d_fluidsurf.errors import InputError, InputTypeError
from pipelines.benchmarks import benchmark as B
from pipelines.benchmarks.scenes import SPACING, dam_break_scene

ROOT = Path(__file__).resolve().parents[1]

HAVE_SPLASHSURF = importlib.util.find_spec("pysplashsurf") is not None


# --------------------------------------------------------------------------- FLOPs of the dense form


@pytest.mark.parametrize("channels, hidden", [((16, 32, 32, 64), (64, 32)), ((3, 5, 7, 11), (6, 4))])
@pytest.mark.parametrize("tile", [8, 16])
def test_dense_flops_match_torch_flop_counter(channels, hidden, tile):
    """Our closed-form count equals torch's own op counting on model.dense over one tile."""
    model = FluidSDFNet(channels, hidden).eval()
    L = tile + 7
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        out = model.dense(torch.zeros(1, 1, L, L, L))
    assert out.shape == (1, 1, tile, tile, tile)
    assert 2 * sum(B.dense_layer_macs(channels, hidden, tile).values()) == counter.get_total_flops()
    assert B.dense_flops_per_node(channels, hidden, tile) == pytest.approx(counter.get_total_flops() / tile**3)


def test_dense_macs_of_boxes_and_masked_heads_match_torch_flop_counter():
    """The count reconstruct reports (network_flops): any box, the head on masked nodes only."""
    from o3d_fluidsurf.model.network import dense_macs, head_rows

    model = FluidSDFNet().eval()
    mask = torch.zeros(1, 9, 5, 16, dtype=torch.bool)
    mask[0, ::2, 1:, 3:11] = True
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        out = model.dense_values(torch.zeros(1, 1, 16, 12, 23), mask)
    assert out.shape == (int(mask.sum()),)
    assert head_rows(int(mask.sum())) == 1024 and head_rows(1024) == 1024 and head_rows(1025) == 2048
    macs = dense_macs(model.channels, model.hidden, (16, 12, 23), head_nodes=head_rows(int(mask.sum())))
    assert 2 * sum(macs.values()) == counter.get_total_flops()


def test_dense_flops_of_the_default_tile_are_far_below_the_per_node_form():
    """Shift-and-stitch shares the conv work: the per-node form (8³ window per node) costs far more."""
    model = FluidSDFNet().eval()
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(torch.zeros(1, 1, 8, 8, 8))
    per_node_form = counter.get_total_flops()
    dense = B.dense_flops_per_node(model.channels, model.hidden, ReconstructionParams().tile_nodes)
    assert dense < per_node_form / 5


@pytest.mark.parametrize(
    "kwargs",
    [{"tile_nodes": 0}, {"tile_nodes": 2.5}, {"tile_nodes": True}, {"channels": (1, 2, 3)}, {"hidden": (4, 0)}],
)
def test_dense_layer_macs_rejects_bad_arguments(kwargs):
    args = {"channels": (16, 32, 32, 64), "hidden": (64, 32), "tile_nodes": 8, **kwargs}
    with pytest.raises(ValueError):
        B.dense_layer_macs(**args)


# --------------------------------------------------------------------------- scene


def test_scene_is_deterministic_and_seeded():
    a, dx_a = dam_break_scene(20_000)
    b, dx_b = dam_break_scene(20_000)
    c, _ = dam_break_scene(20_000, seed=1)
    assert dx_a == dx_b and np.array_equal(a, b)
    assert a.shape == c.shape and not np.array_equal(a, c)
    assert a.dtype == np.float64 and a.shape[1] == 3
    assert abs(len(a) - 20_000) < 0.05 * 20_000


@pytest.mark.parametrize("ppc", [1.0, 2.0, 4.0])
def test_scene_has_ppc_particles_per_cell_in_the_block(ppc):
    """Count particles in a box deep inside the block (59 × 29 × 29 lattice sites at 60 K), in cells of Δx.

    The box's faces lie on lattice mid-planes, which the ±¼-spacing jitter never crosses.
    """
    pts, dx = dam_break_scene(60_000, ppc=ppc)
    assert dx == pytest.approx(SPACING * ppc ** (1 / 3))
    lo = np.array([10, 5, 3]) * SPACING
    hi = np.array([40, 20, 15]) * SPACING
    inside = np.all((pts >= lo) & (pts < hi), axis=1).sum()
    cells = np.prod(hi - lo) / dx**3
    assert inside / cells == pytest.approx(ppc, rel=0.01)


@pytest.mark.parametrize("bad, error", [(50, InputError), (1000.5, InputTypeError), ("1000", InputTypeError)])
def test_scene_rejects_bad_sizes(bad, error):
    with pytest.raises(error, match="n_particles"):
        dam_break_scene(bad)


def test_scene_rejects_bad_ppc():
    with pytest.raises(InputError, match="ppc"):
        dam_break_scene(1000, ppc=0.0)


# --------------------------------------------------------------------------- splashsurf set-up


def test_splashsurf_cube_edge_is_our_h():
    kw = B.splashsurf_parameters(SPACING, 0.0063)
    assert kw["particle_radius"] == pytest.approx(SPACING / 2)
    assert kw["cube_size"] * kw["particle_radius"] == pytest.approx(0.0063)
    assert kw["smoothing_length"] == 2.0
    with pytest.raises(ValueError, match="spacing"):
        B.splashsurf_parameters(0.0, 0.01)
    with pytest.raises(ValueError, match="h"):
        B.splashsurf_parameters(0.01, float("nan"))


def test_nn_spacing_of_a_lattice_is_its_spacing():
    g = np.stack(np.meshgrid(*(np.arange(12),) * 3, indexing="ij"), -1).reshape(-1, 3) * 0.05
    assert B.nn_spacing(g) == pytest.approx(0.05)
    assert B.nn_spacing(g + 7.0, sample=100) == pytest.approx(0.05)
    with pytest.raises(ValueError):
        B.nn_spacing(np.zeros((5, 3)))


def test_matmul_rate_is_positive_and_checks_dtype():
    assert B.matmul_rate("float32", n=64, reps=2) > 0
    with pytest.raises(ValueError, match="dtype"):
        B.matmul_rate("float16", n=64)


# --------------------------------------------------------------------------- summaries


def _row(total, inference=1.0, rss=1e9, **extra):
    return {
        "total_s": total,
        "reconstruct_s": total - 0.5,
        "mesh_s": 0.5,
        "vdb_s": 0.2,
        "vdb_bytes": 1000,
        "mesh_vertices": 10,
        "mesh_triangles": 20,
        "stages_s": {"pruning": 0.1, "inference": inference, "mesh": 0.5},
        "precision": "float32",
        "nodes_computed": 1000,
        "nodes_inferred": 900,
        "flops_per_node": 2e6,
        "tile_nodes": 8,
        "network_flop_rate": 1000 * 2e6 / inference,
        "rss_baseline_bytes": rss / 2,
        "rss_peak_bytes": rss,
        "rss_peak_scope": "run",
        "warmup_s": 1.0,
        **extra,
    }


def test_summarise_medians_ratio_and_network_fraction():
    entry = {
        "ours": [_row(4.0), _row(6.0, rss=2e9), _row(5.0)],
        "splashsurf": [
            {
                "total_s": 2.0,
                "mesh_vertices": 11,
                "mesh_triangles": 22,
                "rss_peak_bytes": 3e8,
                "rss_baseline_bytes": 1e8,
                "rss_peak_scope": "run",
            },
            {"error": "boom"},
        ],
    }
    s = B.summarise(entry, {"float32": 4e9, "bfloat16": 8e9})
    assert s["ours_total_s"] == 5.0 and s["ours_total_min_s"] == 4.0
    assert s["splashsurf_total_s"] == 2.0 and s["ratio"] == 2.5
    assert s["ours_rss_peak_bytes"] == 2e9  # the worst repeat
    assert s["network_matmul_fraction"] == pytest.approx(2e9 / 4e9)
    assert s["repeats_splashsurf"] == 1 and s["errors"] == ["boom"]
    assert list(s["stages_s"]) == ["pruning", "inference", "mesh"]
    assert "splashsurf" in B.format_scene(
        {
            **entry,
            "summary": s,
            "particles": 10,
            "particles_requested": 10,
            "voxel_size": 0.01,
            "h": 0.005,
            "splashsurf_params": B.splashsurf_parameters(0.01, 0.005),
        }
    )


def test_summarise_without_splashsurf():
    s = B.summarise({"ours": [_row(4.0)], "splashsurf": []}, None)
    assert s["ratio"] is None and s["splashsurf_total_s"] is None and s["network_matmul_fraction"] is None
    assert s["ours_total_s"] == 4.0


def test_failing_worker_reports_an_error(tmp_path):
    spec = {
        "threads": 1,
        "cases": [
            {
                "points": str(tmp_path / "missing.npy"),
                "voxel_size": 0.01,
                "splashsurf": B.splashsurf_parameters(0.01, 0.005),
            }
        ],
    }
    r = B.run_worker("splashsurf", spec, tmp_path)
    assert "error" in r and "exited with" in r["error"]
    with pytest.raises(ValueError, match="kind"):
        B.run_worker("theirs", spec, tmp_path)


# --------------------------------------------------------------------------- a small real run


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """The benchmark end to end at ~5 K particles, one repeat (workers are real subprocesses)."""
    out = tmp_path_factory.mktemp("bench") / "r.json"
    assert (
        B.main(
            [
                "--particles",
                "5000",
                "--repeat",
                "1",
                "--threads",
                "1",
                "--warmup",
                "0",
                "--matmul-n",
                "256",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    return json.loads(out.read_text())


def test_small_run_ours_fields(small_run):
    r = small_run
    assert r["threads"] == 1 and set(r["matmul_flop_rate"]) == {"float32", "bfloat16"}
    from o3d_fluidsurf.model.inference import cpu_has_native_bf16

    assert r["matmul_flop_rate"]["float32"] > 0
    # emulated bfloat16 is not measured (minutes per product)
    bf16 = r["matmul_flop_rate"]["bfloat16"]
    assert bf16 > 0 if cpu_has_native_bf16() else bf16 is None
    assert r["machine"]["cores"] >= 1 and r["command"].startswith(
        "python -m pipelines.benchmarks.benchmark --particles 5000"
    )
    (scene,) = r["scenes"]
    pts, dx = dam_break_scene(5000)
    assert scene["particles"] == len(pts) and scene["voxel_size"] == dx and scene["h"] == dx / 2
    (ours,) = scene["ours"]
    assert "error" not in ours, ours
    assert set(B.STAGES) <= set(ours["stages_s"]) and all(v >= 0 for v in ours["stages_s"].values())
    assert ours["total_s"] == pytest.approx(ours["reconstruct_s"] + ours["mesh_s"])
    assert ours["stages_s"]["mesh"] == ours["mesh_s"]
    assert ours["mesh_triangles"] > 1000 and ours["mesh_vertices"] > 500
    assert ours["vdb_bytes"] is None or ours["vdb_bytes"] > 0
    assert ours["precision"] in ("float32", "bfloat16")
    assert 0 < ours["nodes_inferred"] <= ours["nodes_computed"]
    # counted by the reconstruction: regions share margins and the head runs on inferred nodes only,
    # so at most the per-tile count
    assert ours["flops_per_node"] == pytest.approx(ours["network_flops"] / ours["nodes_computed"])
    assert 0 < ours["flops_per_node"] <= B.dense_flops_per_node((16, 32, 32, 64), (64, 32), ours["tile_nodes"])
    assert ours["network_flop_rate"] == pytest.approx(
        ours["nodes_computed"] * ours["flops_per_node"] / ours["stages_s"]["inference"]
    )
    assert 0 < ours["rss_baseline_bytes"] <= ours["rss_peak_bytes"] <= ours["rss_process_peak_bytes"]
    s = scene["summary"]
    assert s["ours_total_s"] == ours["total_s"]
    assert s["network_matmul_fraction"] == pytest.approx(
        ours["network_flop_rate"] / r["matmul_flop_rate"][ours["precision"]]
    )


def test_small_run_splashsurf_fields(small_run):
    (scene,) = small_run["scenes"]
    if not HAVE_SPLASHSURF:
        assert scene["splashsurf"] == [] and scene["summary"]["ratio"] is None
        pytest.skip("pysplashsurf is not installed (the benchmark ran ours only)")
    (theirs,) = scene["splashsurf"]
    assert "error" not in theirs, theirs
    kw = scene["splashsurf_params"]
    assert kw["particle_radius"] == SPACING / 2 and kw["cube_size"] * kw["particle_radius"] == pytest.approx(scene["h"])
    assert theirs["total_s"] > 0 and theirs["mesh_triangles"] > 1000
    assert 0 < theirs["rss_baseline_bytes"] <= theirs["rss_peak_bytes"]
    assert scene["summary"]["ratio"] == pytest.approx(scene["ours"][0]["total_s"] / theirs["total_s"])
    # both meshes are of the same fluid at the same spacing: their sizes agree within a factor
    ratio = scene["ours"][0]["mesh_triangles"] / theirs["mesh_triangles"]
    assert 0.5 < ratio < 2.0


# --------------------------------------------------------------------------- docs/performance.md


def _fake_results(path: Path, sizes, seconds_per_particle, splash_per_particle, peak_per_particle):
    """A results file of made-up numbers with the benchmark's own schema (for the doc generator only)."""
    scenes = []
    for n in sizes:
        ours = _row(seconds_per_particle * n, inference=0.5 * seconds_per_particle * n, rss=peak_per_particle * n)
        theirs = {
            "total_s": splash_per_particle * n,
            "mesh_vertices": 5,
            "mesh_triangles": 9,
            "rss_peak_bytes": 1e8,
            "rss_baseline_bytes": 5e7,
            "rss_peak_scope": "run",
        }
        entry = {
            "scene": "dam_break",
            "particles_requested": n,
            "particles": n,
            "voxel_size": 0.0126,
            "h": 0.0063,
            "spacing": SPACING,
            "splashsurf_params": B.splashsurf_parameters(SPACING, 0.0063),
            "ours": [ours],
            "splashsurf": [theirs],
        }
        entry["summary"] = B.summarise(entry, {"float32": 1e11, "bfloat16": 4e11})
        scenes.append(entry)
    data = {
        "command": f"python -m pipelines.benchmarks.benchmark --particles {' '.join(map(str, sizes))}",
        "machine": {"cpu": "Test CPU", "cores": 2, "threads": 2},
        "matmul_flop_rate": {"float32": 1e11, "bfloat16": 4e11},
        "matmul_n": 2048,
        "warmup_particles": 20000,
        "scenes": scenes,
        "frames": [],
    }
    path.write_text(json.dumps(data))
    return path


def test_write_doc_figures_plot_and_kept_sections(tmp_path):
    a = _fake_results(tmp_path / "a.json", [100_000, 300_000], 1e-5, 5e-6, 2000.0)
    b = _fake_results(tmp_path / "b.json", [1_000_000, 3_000_000], 1e-5, 5e-6, 2000.0)
    doc = tmp_path / "docs" / "performance.md"
    doc.parent.mkdir()
    doc.write_text("# Performance\n\n## bfloat16 accuracy (hand-written)\n\nkeep me\n")
    plot = tmp_path / "docs" / "images" / "scaling.png"
    B.write_doc([a, b], doc, plot, command="python -m pipelines.benchmarks.benchmark --write-doc a.json b.json")
    text = doc.read_text()
    assert "keep me" in text and text.count(B.DOC_BEGIN) == 1
    assert "Test CPU, 2 cores" in text and "--write-doc a.json b.json" in text and "--particles 100000 300000" in text
    assert "ratio ours/splashsurf **2.00×**" in text  # 10 s against 5 s at 1 M
    assert "10.00× for 10.00× the particles" in text  # 300 K → 3 M, linear by construction
    assert "ours 2.00 GB (≤ 3 GB: met)" in text
    # 1000 nodes × 2 MFLOP over 5 s = 0.4 GFLOP/s of a 100 GFLOP/s float32 matmul
    assert "**0.4 %** of the float32 matmul rate" in text
    assert "Sizes not in these results" not in text
    assert "](images/scaling.png)" in text
    assert 0 < plot.stat().st_size < B.PNG_LIMIT and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a rebuild replaces the generated section only
    before = text
    c = _fake_results(tmp_path / "c.json", [1_000_000], 2e-5, 5e-6, 4000.0)
    B.write_doc([a, b, c], doc, plot)
    text = doc.read_text()
    assert text.count(B.DOC_BEGIN) == 1 and "keep me" in text and text != before
    assert "**4.00×**" in text and "(over 3 GB: not met)" in text


def test_write_doc_named_section_sits_beside_the_main_one(tmp_path):
    a = _fake_results(tmp_path / "a.json", [1_000_000], 1e-5, 5e-6, 2000.0)
    c = _fake_results(tmp_path / "c.json", [1_000_000], 2e-5, 5e-6, 4000.0)
    doc = tmp_path / "performance.md"
    B.write_doc([a], doc, tmp_path / "scaling.png")
    B.write_doc([c], doc, tmp_path / "scaling_avx2.png", section="avx2")
    text = doc.read_text()
    begin, end = B.doc_markers("avx2")
    assert text.count(B.DOC_BEGIN) == 1 and text.count(begin) == 1 and text.count(end) == 1
    assert "**2.00×**" in text and "**4.00×**" in text
    assert "## Ours against splashsurf (avx2)" in text and "](scaling_avx2.png)" in text
    # rebuilding the main section keeps the named one, and the other way round
    B.write_doc([c], doc, tmp_path / "scaling.png")
    text = doc.read_text()
    assert text.count(begin) == 1 and "**2.00×**" not in text
    with pytest.raises(B.BenchmarkError, match="section must be"):
        B.doc_markers("a b")
    # from the command line, with a heading of its own and the command quoted as run
    args = ["--write-doc", str(c), "--section", "avx2", "--title", "On AVX2 (float32)"]
    assert B.main([*args, "--doc", str(doc), "--plot", str(tmp_path / "scaling_avx2.png")]) == 0
    text = doc.read_text()
    assert text.count(begin) == 1 and "## On AVX2 (float32)" in text and "'On AVX2 (float32)'" in text
    assert "## Ours against splashsurf (avx2)" not in text and text.count(B.DOC_BEGIN) == 1
    # a bad name, or the flags without --write-doc: one line from argparse, the doc untouched
    for bad in ([*args[:3], "a b"], ["--section", "avx2"], ["--title", "T"]):
        with pytest.raises(SystemExit) as e:
            B.main([*bad, "--doc", str(doc), "--plot", str(tmp_path / "x.png")])
        assert e.value.code == 2
    assert doc.read_text() == text


def test_write_doc_on_small_sizes_says_what_is_missing(tmp_path):
    a = _fake_results(tmp_path / "a.json", [20_000, 50_000], 1e-4, 1e-5, 1e4)
    doc = tmp_path / "performance.md"
    B.write_doc([a], doc, tmp_path / "scaling.png")
    text = doc.read_text()
    assert "1 M particles: not in these results" in text
    assert "Sizes not in these results: 100,000, 300,000, 1,000,000, 3,000,000" in text
    assert "not measured" in text


def test_write_doc_without_scenes_fails(tmp_path):
    a = tmp_path / "a.json"
    a.write_text(json.dumps({"scenes": [], "frames": []}))
    with pytest.raises(B.BenchmarkError, match="no scene results"):
        B.write_doc([a], tmp_path / "p.md", tmp_path / "s.png")
    assert not (tmp_path / "p.md").exists()


def test_cli_rejects_bad_flags(capsys):
    for argv in (["--particles", "0"], ["--threads", "-1"], ["--repeat", "x"], ["--write-doc", "/nonexistent.json"]):
        with pytest.raises(SystemExit) as exc:
            B.main(argv)
        assert exc.value.code == 2
    assert "positive integer" in capsys.readouterr().err


def test_merge_results_later_file_wins(tmp_path):
    a = _fake_results(tmp_path / "a.json", [100_000], 1e-5, 5e-6, 1.0)
    b = _fake_results(tmp_path / "b.json", [100_000], 3e-5, 5e-6, 1.0)
    merged = B._merge_results([a, b])
    (scene,) = merged["scenes"]
    assert scene["summary"]["ours_total_s"] == pytest.approx(3.0)
    assert len(merged["commands"]) == 2 and copy.deepcopy(merged) == merged


def test_network_rates_cover_every_variant():
    from o3d_fluidsurf.model.inference import cpu_has_native_bf16

    rates = B.network_rates(tiles=2, reps=1)
    want = {"float32", "float32 prepared"} | ({"bfloat16", "bfloat16 prepared"} if cpu_has_native_bf16() else set())
    assert set(rates) == want
    assert all(np.isfinite(v) and v > 0 for v in rates.values())


def test_bench_regions_prints_the_relative_costs(capsys):
    from pipelines.investigations import bench_regions

    assert bench_regions.main(["--repeat", "1", "--precision", "float32"]) == 0
    out = capsys.readouterr().out.splitlines()
    rows = [line.split() for line in out if line[:1].isdigit()]
    assert [r[0] for r in rows] == ["8³", "16³", "24³"]
    assert float(rows[0][-1]) == 1.0 and all(float(r[2]) > 0 for r in rows)


def test_ab_versions_summary():
    from pipelines.tools import ab_versions

    s = ab_versions.summarise([2.0, 4.0, 3.0], [1.0, 4.0, 3.3])
    assert s["before_median_s"] == 3.0 and s["after_median_s"] == 3.3
    assert s["ratio_of_medians"] == pytest.approx(1.1)
    assert s["median_pair_ratio"] == pytest.approx(1.0)  # ratios 0.5, 1.0, 1.1
    with pytest.raises(ValueError, match="as many runs"):
        ab_versions.summarise([1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="positive"):
        ab_versions.summarise([0.0], [1.0])


def test_bench_int8_times_each_conv_in_both_arithmetics():
    from pipelines.investigations import bench_int8

    model = FluidSDFNet()
    shapes = bench_int8.layer_shapes(model, 8)
    # the dense form's edges on 8³ nodes: 15 cells → 14 → 13 → pool 12 → conv2 10 → conv3 8
    assert [s[0] for s in shapes] == ["conv1", "conv2", "conv3"]
    assert [s[4] for s in shapes] == [14, 12, 10] and [s[3] for s in shapes] == [1, 2, 2]
    engine = torch.backends.quantized.engine
    rows = bench_int8.measure(1, 8, engines=("onednn", "no-such-engine"))
    assert torch.backends.quantized.engine == engine
    assert [r["layer"] for r in rows] == ["conv1", "conv2", "conv3"]
    for r, (_, cin, cout, _, edge) in zip(rows, shapes):
        assert r["flops"] == 2 * 32 * (edge - (1 if r["layer"] == "conv1" else 2)) ** 3 * cin * cout * 8
        assert r["float32_s"] > 0 and r["no-such-engine"] is None and "no-such-engine_error" in r
        assert r["onednn"] is None or r["onednn"] > 0


@pytest.mark.skipif(importlib.util.find_spec("pymeshlab") is None, reason="pymeshlab not installed")
def test_bench_mesh_times_both_methods_through_the_public_api():
    from pipelines.benchmarks import bench_mesh

    surface = bench_mesh.analytic_surface(3000)
    fast, vf, ff = bench_mesh.run(surface, "fast")
    ref, vr, fr = bench_mesh.run(surface, "reference")
    assert set(fast) == set(ref) == {"marching cubes + weld", "clean-up + Open3D", "total"}
    assert len(ff) > 0 and bench_mesh.same_mesh(vr, fr, vf, ff, atol=1e-9 * surface.voxel_size)
    assert not bench_mesh.same_mesh(vr, fr[::-1, ::-1], vf, ff, atol=1e-9 * surface.voxel_size)  # orientation counts


# --------------------------------------------------------------------------- --cli: the command lines' wall time

HAVE_CLIS = B.cli_executable("o3d-fluidsurf") is not None and B.cli_executable("pysplashsurf") is not None


def test_xyz_f32_is_read_back_by_our_reader(tmp_path):
    from o3d_fluidsurf.formats.particle_files import read_particles

    pts, _ = dam_break_scene(500)
    path = B.write_xyz_f32(pts, tmp_path / "p.xyz")
    assert path.stat().st_size == 12 * len(pts)
    np.testing.assert_array_equal(read_particles(path), pts.astype(np.float32).astype(np.float64))
    with pytest.raises(ValueError):
        B.write_xyz_f32(np.zeros((0, 3)), tmp_path / "q.xyz")


def test_cli_commands_do_the_library_comparisons_job(tmp_path):
    if not HAVE_CLIS:
        pytest.skip("o3d-fluidsurf or pysplashsurf's CLI is not installed")
    kw = B.splashsurf_parameters(SPACING, 0.0063)
    cmds = B.cli_commands(tmp_path / "f.xyz", tmp_path, 0.0126, kw, 2)
    ours, theirs = cmds["ours"], cmds["splashsurf"]
    assert ours[1:3] == ["reconstruct", str(tmp_path / "f.xyz")] and theirs[1:3] == ours[1:3]
    opt = lambda cmd, flag: cmd[cmd.index(flag) + 1]  # noqa: E731
    assert opt(ours, "-o").endswith(".vdb") and opt(ours, "--mesh").endswith(".ply")
    assert float(opt(ours, "--voxel-size")) == 0.0126 and opt(ours, "--threads") == "2"
    assert opt(theirs, "-o").endswith(".ply") and opt(theirs, "-n") == "2"
    assert float(opt(theirs, "-r")) == kw["particle_radius"] and float(opt(theirs, "-l")) == B.SMOOTHING_LENGTH
    assert float(opt(theirs, "-c")) * kw["particle_radius"] == pytest.approx(0.0063)
    assert "--model" not in ours  # the default model unless one is asked for
    fast = B.cli_commands(tmp_path / "f.xyz", tmp_path, 0.0126, kw, 2, model="fast")["ours"]
    assert opt(fast, "--model") == "fast" and fast[: len(ours)] == ours


def test_run_cli_reports_a_failure_and_missing_outputs(tmp_path):
    r = B.run_cli([sys.executable, "-c", "import sys; sys.exit(3)"], 1, [tmp_path / "x.ply"])
    assert r["returncode"] == 3 and "exited with 3" in r["error"] and r["wall_s"] > 0
    r = B.run_cli([sys.executable, "-c", "pass"], 1, [tmp_path / "x.ply"])
    assert r["returncode"] == 0 and "did not write" in r["error"]
    r = B.run_cli([sys.executable, "-c", "import time; time.sleep(5)"], 1, [], timeout=0.2)
    assert "ran over" in r["error"]


def test_cli_mode_tiny_run(tmp_path, capsys):
    """``--cli`` end to end at ~3 K particles: one ABBA pair of real command lines, each run's time and the ratio."""
    if not HAVE_CLIS:
        pytest.skip("o3d-fluidsurf or pysplashsurf's CLI is not installed")
    out = tmp_path / "cli.json"
    argv = ["--cli", "--particles", "3000", "--repeat", "2", "--threads", "1", "--warmup", "0", "--json", str(out)]
    assert B.main(argv) == 0
    printed = capsys.readouterr().out
    assert "ratio ours / splashsurf (median)" in printed and "each run" in printed
    r = json.loads(out.read_text())
    assert r["mode"] == "cli" and r["machine"]["cores"] >= 1
    (sc,) = r["cli_scenes"]
    assert sc["particles"] == len(dam_break_scene(3000)[0]) and sc["input_bytes"] == 12 * sc["particles"]
    assert sc["commands"]["ours"].startswith("o3d-fluidsurf reconstruct ")
    assert sc["commands"]["splashsurf"].startswith("pysplashsurf reconstruct ")
    for who in ("ours", "splashsurf"):
        assert len(sc[who]) == 2
        for row in sc[who]:
            assert "error" not in row, row
            assert row["wall_s"] > 0 and row["rss_peak_bytes"] > 0 and row["mesh_triangles"] > 500
    assert set(sc["ours"][0]["output_bytes"]) == {"ours.vdb", "ours.ply"}
    # ours reports its own seconds (reading to writing), which the process's wall time contains
    assert all(0 < row["self_reported_s"] < row["wall_s"] for row in sc["ours"])
    assert sc["summary"]["ours_self_reported_s"] is not None
    assert set(sc["splashsurf"][0]["output_bytes"]) == {"splashsurf.ply"}
    s = sc["summary"]
    assert s["ours_wall_s_runs"] == [row["wall_s"] for row in sc["ours"]]
    assert s["ratio"] == pytest.approx(s["ours_wall_s"] / s["splashsurf_wall_s"])
    assert len(s["ratio_per_repeat"]) == 2 and all(v > 0 for v in s["ratio_per_repeat"])
    assert 0.5 < s["ours_mesh_triangles"] / s["splashsurf_mesh_triangles"] < 2.0
    # the outputs are removed after each run: nothing of them is left behind
    assert not list(tmp_path.glob("*.ply"))


def test_cli_mode_rejects_frames(capsys):
    with pytest.raises(SystemExit) as exc:
        B.main(["--cli", "--frames"])
    assert exc.value.code == 2


def test_bench_vdb_splits_the_write_into_its_parts(tmp_path, capsys):
    import o3d_fluidsurf as fs
    from o3d_fluidsurf.formats import vdb as V
    from pipelines.benchmarks import bench_vdb

    try:
        V.import_openvdb()
    except fs.VDBError:
        pytest.skip("no OpenVDB bindings")

    pts, dx = dam_break_scene(2000)
    surface = fs.reconstruct(pts, dx)
    patched = (*bench_vdb.PARTS[:3], "import_openvdb")
    originals = {name: getattr(V, name) for name in patched}
    row = bench_vdb.time_write(surface, tmp_path / "a.vdb", repeat=2)
    assert {name: getattr(V, name) for name in patched} == originals  # the writer is restored
    assert set(row) == {*bench_vdb.PARTS, "rest", "total"} and all(row[n] > 0 for n in bench_vdb.PARTS)
    assert row["total"] == pytest.approx(sum(row[n] for n in (*bench_vdb.PARTS, "rest")))
    assert (tmp_path / "a.vdb").stat().st_size > 0
    with pytest.raises(ValueError):
        bench_vdb.time_write(surface, tmp_path / "b.vdb", repeat=0)
    assert bench_vdb.main(["--particles", "2000", "--repeat", "1"]) == 0
    assert "_check_grid" in capsys.readouterr().out


# --------------------------------------------------------------------------- --sequence
def test_sequence_commands_and_summary(tmp_path):
    """The sequence comparison's command lines use both CLIs' frame patterns and range; the
    summary's ratios are per frame, against the library's own reconstruct + mesh mean."""
    from pipelines.benchmarks import bench_sequence as S

    if B.cli_executable("o3d-fluidsurf") is None or B.cli_executable("pysplashsurf") is None:
        pytest.skip("needs both command lines")
    kw = {"particle_radius": 0.005, "smoothing_length": 2.0, "cube_size": 1.26}
    cmds = S.sequence_commands(tmp_path / "f", tmp_path / "o", 4, 0.0126, kw, 2)
    assert (
        cmds["ours"][1:3] == ["sequence", str(tmp_path / "f" / "frame_{}.xyz")] and "--no-pipeline" not in cmds["ours"]
    )
    assert cmds["ours_sequential"][-1] == "--no-pipeline" and cmds["ours_jobs2"][-2:] == ["--jobs", "2"]
    assert (
        cmds["splashsurf"][-4:] == ["-s", "1", "-e", "4"]
        and str(tmp_path / "o" / "splashsurf_{}.ply") in cmds["splashsurf"]
    )
    entry = {
        "frames": 4,
        "particles_per_frame": 1000,
        "voxel_size": 0.0126,
        "threads": 2,
        "precision": "float32",
        "commands": {k: " ".join(v) for k, v in cmds.items()},
        "runs": {
            "ours": [{"wall_s": 8.0, "rss_peak_bytes": 300}, {"wall_s": 10.0, "rss_peak_bytes": 310}],
            "splashsurf": [{"wall_s": 2.0, "rss_peak_bytes": 100}, {"error": "boom"}],
            "library": [{"wall_s": 9.0, "per_frame_s": [1.5, 2.5, 2.0, 2.0], "rss_peak_bytes": 250}],
            "single": [{"wall_s": 3.0, "rss_peak_bytes": 200}],
        },
    }
    s = S.summarise_sequence(entry)
    assert s["ours_per_frame_s"] == pytest.approx(9.0 / 4) and s["splashsurf_per_frame_s"] == pytest.approx(0.5)
    assert s["library_reconstruct_mesh_mean_s"] == pytest.approx(2.0) and s["single_per_frame_s"] == 3.0
    assert s["ratio_ours_library"] == pytest.approx(2.25 / 2.0) and s["ratio_ours_splashsurf"] == pytest.approx(4.5)
    assert s["rss_sequence_over_single"] == pytest.approx(310 / 200) and s["splashsurf_errors"] == ["boom"]
    entry["summary"] = s
    text = S.format_sequence(entry)
    assert s["ratio_ours_library_per_repeat"] == [pytest.approx(2.0 / 2.0)]
    assert "1.12×" in text and "error: boom" in text and "4.50×" in text
