"""The model family table (issue #16): model methods, topology, merging distance, gates, the table."""

from __future__ import annotations

import copy

import numpy as np
import open3d as o3d
import pytest

from o3d_fluidsurf.errors import InputError, ModelError
from o3d_fluidsurf.model.checkpoints import save_checkpoint
from pipelines.evaluation import common as C
from pipelines.evaluation import family as F


@pytest.fixture
def clean_model_methods(monkeypatch):
    monkeypatch.setattr(C, "_MODEL_METHODS", {})
    monkeypatch.setattr(C, "MODEL_SPECS", {})


# --------------------------------------------------------------------------- topology
def test_mesh_topology_counts_pieces_and_handles():
    sphere = o3d.geometry.TriangleMesh.create_sphere(0.3, resolution=12)
    torus = o3d.geometry.TriangleMesh.create_torus(0.4, 0.1, radial_resolution=16, tubular_resolution=8)
    assert C.mesh_topology(sphere) == {
        "pieces": 1,
        "genus": 0,
        "genus_largest": 0,
        "boundary_edges": 0,
        "nonmanifold_edges": 0,
    }
    t = C.mesh_topology(torus)
    assert (t["pieces"], t["genus"], t["genus_largest"]) == (1, 1, 1)
    two = copy.deepcopy(sphere).translate((2.0, 0.0, 0.0)) + torus
    t2 = C.mesh_topology(two)
    assert (t2["pieces"], t2["genus"]) == (2, 1)
    assert C.mesh_topology(o3d.geometry.TriangleMesh())["pieces"] == 0


def test_open_pieces_are_left_out_of_the_genus():
    sphere = o3d.geometry.TriangleMesh.create_sphere(0.3, resolution=12)
    sphere.remove_triangles_by_index([0])
    t = C.mesh_topology(sphere)
    assert t["boundary_edges"] == 3 and t["genus"] == 0


# --------------------------------------------------------------------------- model methods
def test_register_models_by_name_and_path(tmp_path, random_model, clean_model_methods):
    path = save_checkpoint(random_model, tmp_path / "narrow.pt")
    labels = C.register_models(["v1", str(path)])
    assert labels == ["ours-v1", "ours-narrow"]
    methods = C.select_methods(["ours-narrow", "zhu_bridson"])
    assert list(methods) == ["ours-narrow", "zhu_bridson"]
    ident = C.method_identity("ours-narrow")
    assert len(ident["model_sha256"]) == 64
    assert C.method_identity("ours-v1") != ident
    assert C.method_identity("zhu_bridson") == {}
    pts = np.random.default_rng(0).uniform(0.4, 0.5, (40, 3))
    surf = methods["ours-narrow"](pts, voxel_size=0.01, particle_spacing=0.01)
    assert surf.voxel_size == pytest.approx(0.01)


def test_register_models_refuses_bad_models_and_clashing_labels(tmp_path, random_model, clean_model_methods):
    with pytest.raises(ModelError, match="unknown model"):
        C.register_models(["fastest"])
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    torch_model = copy.deepcopy(random_model)
    p1 = save_checkpoint(random_model, tmp_path / "a" / "m.pt")
    with __import__("torch").no_grad():
        next(torch_model.parameters()).add_(1.0)
    p2 = save_checkpoint(torch_model, tmp_path / "b" / "m.pt")
    with pytest.raises(InputError, match="ours-m"):
        C.register_models([p1, p2])


def test_speed_unit_counts_flops_per_node(tmp_path, random_model):
    path = save_checkpoint(random_model, tmp_path / "r.pt")
    s = F._speed(str(path), F.CONFIGS["tiny"]["speed"])
    assert s["nodes_inferred"] > 0 and s["nodes_per_s_inference"] > 0
    assert s["flops_per_node"] == pytest.approx(s["network_flops"] / s["nodes_inferred"])
    # dense boxes compute more nodes than they keep: a real scene costs more per node than an unbounded box
    assert s["flops_per_node"] >= s["dense_flops_per_node"] > 0
    assert s["channels"] == [16, 32, 32, 64]


# --------------------------------------------------------------------------- merging distance
def test_merge_distance_bisects_the_bracket(monkeypatch):
    cfg = {"h": 0.01, "ppc": 2.0}
    join = 2.13  # Δx: the fake method joins below this spacing
    rows = [{"spacing_dx": s, "components": 1 if s < join else 8} for s in (6.0, 4.0, 3.0, 2.5, 2.0, 1.0)]
    monkeypatch.setattr(
        F, "_line_or_plane_components", lambda method, case, spacing, mcfg: 1 if spacing / 0.02 < join else 8
    )
    d = F.merge_distance(None, "line", {"rows": rows}, cfg, steps=6)
    assert d["bracket_dx"] == [2.0, 2.5]
    assert abs(d["spacing_dx"] - join) <= d["half_width_dx"] + 1e-12
    assert d["half_width_dx"] == pytest.approx(0.5 / 2**7)
    never = F.merge_distance(None, "line", {"rows": [{"spacing_dx": 2.0, "components": 3}]}, cfg, 3)
    assert never["spacing_dx"] is None and never["note"] == "never one component"
    start = F.merge_distance(None, "line", {"rows": [{"spacing_dx": 6.0, "components": 1}]}, cfg, 3)
    assert start["note"] == "joined_from_start"


# --------------------------------------------------------------------------- gates
def _row(method, e=0.2, rms=0.1, jitter=0.01, radius=1.0, line=2.0, holes=0, sheet=0.0, model=True, pieces=6):
    frames = {"0": e, "0.75": e, "1.5": e}
    r = {
        "method": method,
        "model": model,
        "jitter": {"translate": jitter, "rotate": jitter},
        "monotonic": {"line": True, "plane": True},
        "sheet_holes": sheet,
        "merge_dx": {"line": line, "plane": 1.5},
        "merge_pm_dx": {"line": 0.05, "plane": 0.05},
        "merge_note": {},
        "collision": {"pieces": pieces, "handles": 0},
    }
    for s in ("sphere", "bumpy"):
        r[f"E_{s}"] = {"0": e, "T/4": e, "T/2": e, "mean": e, "frames": frames}
        r[f"T2_{s}"] = {"pieces": 1, "genus": holes}
    if model:
        r.update({"sphere_rms": {"2": rms}, "isolated_radius": radius, "isolated_closed": True})
    return r


def test_gates_pass_and_fail_on_the_issue_rules():
    rows = [
        _row("ours-v1", e=0.3, line=3.2),
        _row("ours-good", e=0.2, rms=0.104, jitter=0.0109, radius=0.9, line=2.2),
        _row("ours-bad", e=0.35, rms=0.2, jitter=0.02, radius=0.7, line=2.6, holes=2, sheet=0.1, pieces=1),
        _row("splashsurf", e=0.3, model=False, pieces=6),
    ]
    g = F.gates(rows, ["ours-v1", "ours-good", "ours-bad"])
    assert F.passes_all(g["ours-good"]), g["ours-good"]
    bad = g["ours-bad"]
    assert not any(v["pass"] for v in bad.values()), bad
    assert not F.passes_all(g["ours-v1"])  # v1 cannot beat 0.9 × itself, nor join at 3.2Δx
    assert g["ours-v1"]["sphere RMS 2 ppc <= +5 %"]["pass"]


def test_collision_gate_counts_pieces_against_splashsurf():
    gate = "collision frame: pieces >= splashsurf"
    rows = [_row("ours-v1"), _row("ours-x", pieces=5), _row("splashsurf", model=False, pieces=6)]
    assert F.gates(rows, ["ours-x"])["ours-x"][gate]["pass"] is False
    rows[1] = _row("ours-x", pieces=7)
    assert F.gates(rows, ["ours-x"])["ours-x"][gate]["pass"] is True
    rows[1]["collision"] = {"pieces": None, "handles": None}  # the method failed on the frame
    assert F.gates(rows, ["ours-x"])["ours-x"][gate]["pass"] is None


def test_no_holes_gate_only_where_splashsurf_has_none():
    rows = [_row("ours-v1"), _row("ours-x", e=0.1, holes=1), _row("splashsurf", e=0.3, holes=3, model=False)]
    assert F.gates(rows, ["ours-x"])["ours-x"]["no T/2 holes where splashsurf has none"]["pass"]
    rows[-1] = _row("splashsurf", e=0.3, holes=0, model=False)
    assert not F.gates(rows, ["ours-x"])["ours-x"]["no T/2 holes where splashsurf has none"]["pass"]


def test_one_pass_speed_unit_counts_per_fine_node(tmp_path):
    """A one-pass model (issue #24) goes through the family's speed unit; its dense count
    is per fine node (8 per coarse node), so it compares with a staggered model's."""
    from o3d_fluidsurf.model.one_pass import OnePassSDFNet

    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    path = save_checkpoint(OnePassSDFNet(8).eval(), tmp_path / "op.pt")
    s = F._speed(str(path), F.CONFIGS["tiny"]["speed"])
    assert s["head"] == "one_pass" and s["nodes_inferred"] > 0
    # ~1/8 of a staggered pass per fine node (+ conv0's 8 inputs, the 8-wide last layer)
    assert 74_177.9 / 10 < s["dense_flops_per_node"] < 74_177.9 / 6


def test_monotone_allows_one_frame_specks():
    assert F.monotone_but_specks([16, 16, 2, 1]) == (True, [])
    assert F.monotone_but_specks([30, 32, 4, 1]) == (True, [1])
    assert F.monotone_but_specks([30, 32, 33, 1]) == (False, [])
    assert F.monotone_but_specks([16, 26, 9, 1]) == (False, [])  # 10 more pieces than the line's 16: no speck
    assert F.monotone_but_specks([209, 215, 150]) == (True, [1])  # 6 ≤ 5 % of 209
    assert F.monotone_but_specks([5, 3, 4]) == (False, [])  # a rise in the last frame is no speck
    assert F.monotone_but_specks([5, None, 4]) == (False, [])


def test_gates_24_on_the_issue_rules():
    rows = [
        _row("ours-v1", e=0.30, jitter=0.010),
        _row("ours-good", e=0.29, rms=0.105, jitter=0.014),
        _row("ours-bad", e=0.33, rms=0.12, jitter=0.016, radius=0.8, sheet=0.1),
        _row("splashsurf", e=0.3, jitter=0.05, model=False),
    ]
    for r in rows[:3]:
        r.update(torus_rms=0.07, cylinder_rms=0.10)
    comps = {"ours-good": {"line": [30, 32, 4, 1], "plane": [9, 5, 1]}}
    spray = {"ours-v1": {"pieces": 300, "handles": 120}, "ours-good": {"pieces": 600, "handles": 20}}
    spray["ours-bad"] = {"pieces": 200, "handles": 20}
    g = F.gates_24(rows, ["ours-v1", "ours-good", "ours-bad"], comps, spray)
    assert F.passes_all(g["ours-good"]), g["ours-good"]
    assert "speck at frame 1" in g["ours-good"]["merging monotone (one-frame speck allowed), no sheet holes"]["why"]
    assert not any(v["pass"] for v in g["ours-bad"].values()), g["ours-bad"]
    # E 1.1x splashsurf's fails even when the mean beats v1's; jitter over 0.33x splashsurf fails
    rows[1] = {**_row("ours-good", e=0.29, jitter=0.0175), "torus_rms": 0.07, "cylinder_rms": 0.10}
    rows[1]["E_sphere"]["frames"]["1.5"] = 0.33
    g = F.gates_24(rows, ["ours-good"], comps, spray)["ours-good"]
    assert g["Enright: every frame <= 1.05x splashsurf, mean <= v1"]["pass"] is False
    assert g["jitter <= 1.5x v1 and <= 0.33x splashsurf"]["pass"] is False
    assert (
        F.gates_24(rows, ["ours-good"])["ours-good"]["spray (200 K dam break): handles <= v1, pieces >= v1"]["pass"]
        is None
    )


# --------------------------------------------------------------------------- the table, end to end
@pytest.mark.slow
def test_family_tiny_end_to_end(tmp_path, random_model, clean_model_methods):
    path = save_checkpoint(random_model, tmp_path / "random.pt")
    s = F.run(tmp_path / "out", "tiny", ["v1", str(path)], baselines=["zhu_bridson"], log=lambda _: None)
    assert [r["method"] for r in s["rows"]] == ["ours-v1", "ours-random", "zhu_bridson"]
    assert set(s["gates"]) == {"ours-v1", "ours-random"}
    md = tmp_path / "family.md"
    text = F.write_markdown(s, md, "cmd", tmp_path / "out" / "family")
    assert md.read_text(encoding="utf-8") == text
    lines = [ln for ln in text.splitlines() if ln.startswith("| ")]
    assert sum(ln.startswith("| **ours-") for ln in lines) == 2
    assert (tmp_path / "out" / "family" / "summary.json").is_file()
    # cached: a second run computes nothing and gives the same rows
    again = F.run(tmp_path / "out", "tiny", ["v1", str(path)], baselines=["zhu_bridson"], log=lambda _: None)
    assert C.jsonable(again["rows"]) == C.jsonable(s["rows"])


def test_relink_keeps_targets_and_anchors(tmp_path):
    src, dst = tmp_path / "docs" / "results" / "models_full", tmp_path / "training"
    text = "![a](family/x.png) [b](../../../training/CARD.md#sec) [c](https://e.org/y) [d](#here)"
    out = F._relink(text, src, dst)
    assert out == "![a](../docs/results/models_full/family/x.png) [b](CARD.md#sec) [c](https://e.org/y) [d](#here)"
