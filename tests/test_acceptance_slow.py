"""The model issue's acceptance figures as a gate (slow: ``make test-slow``).

Same measurement as ``python -m training.evaluate`` (seed 99, Δx = 0.02).
"""

from __future__ import annotations

import pytest

import o3d_fluidsurf as fs

pytestmark = pytest.mark.slow


def test_sphere_accuracy_table(shipped_model_path):
    from training.evaluate import sphere_table

    rows = sphere_table(fs.load_model(shipped_model_path), 99, (1, 2, 4, 8))
    for r in rows:
        assert r["closed"]
        if r["ppc"] >= 2:
            assert abs(r["mean"]) <= 0.15 and r["rms"] <= 0.1, r
    rms = [r["rms"] for r in rows]
    assert rms == sorted(rms, reverse=True)  # smoother as the density rises


def test_isolated_particles(shipped_model_path):
    from training.evaluate import isolated

    res = isolated(fs.load_model(shipped_model_path))
    assert res["single_closed"] and abs(res["single_radius_mean"] - 1.0) <= 0.15
    assert res["components_1.5dx"] == 1 and res["components_6dx"] == 2
