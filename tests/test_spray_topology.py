"""The spray-topology probe (pipelines/investigations/spray_topology.py) on a small dam break."""

from __future__ import annotations

import pytest

from pipelines.evaluation import common as C
from pipelines.investigations.spray_topology import markdown, measure


@pytest.fixture()
def clean_model_methods(monkeypatch):
    # register_models adds to module-level tables: keep other tests' registrations out
    monkeypatch.setattr(C, "_MODEL_METHODS", {})
    monkeypatch.setattr(C, "MODEL_SPECS", {})


def test_rows_and_picture_for_a_model_and_a_baseline(tmp_path, clean_model_methods):
    pic = tmp_path / "spray.png"
    rows = measure(3000, ["v1"], ["zhu_bridson"], pic)
    assert [r["method"] for r in rows] == ["ours-v1", "zhu_bridson"]
    for r in rows:
        assert r["pieces"] >= 1 and r["handles"] >= 0 and r["area"] > 0 and r["volume"] > 0
    assert pic.is_file() and not list(tmp_path.glob("spray_*.png"))  # the panels are folded into one picture
    text = markdown(rows, 3000)
    assert "| ours-v1 |" in text and "| zhu_bridson |" in text
