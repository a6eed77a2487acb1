"""The bfloat16 path on its own terms, on every CPU (emulated where there are no bfloat16 units).

The rest of the suite runs "auto" as float32 (``O3D_FLUIDSURF_PRECISION``, tests/conftest.py)
and pins float32 where it compares arithmetic paths. The tolerances here come from the
measured table ``docs/performance/bf16_paths.json`` (``python -m pipelines.tools.measure_precision``,
three seeds of the 24 K-particle ball with strays, with and without doubling, on a Zen 5
EPYC, family 26 model 2): compiled against reference in bfloat16 at most 0.0050 Δx,
bfloat16 against float32 at most 0.070 Δx. Each bound is about twice the largest measured.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import o3d_fluidsurf as fs
from o3d_fluidsurf.errors import InputError
from o3d_fluidsurf.kernels.runtime import reference_kernels
from o3d_fluidsurf.model.inference import PRECISION_ENV, resolve_precision
from tests.conftest import ball_particles

#: bfloat16, compiled kernels and head against the numpy references and torch head (Δx)
BF16_COMPILED_VS_REFERENCE = 0.01
#: bfloat16 against float32, both compiled (Δx)
BF16_VS_FLOAT32 = 0.15


def test_auto_follows_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    cpu = torch.device("cpu")
    for forced in ("float32", "bfloat16"):
        monkeypatch.setenv(PRECISION_ENV, forced)
        assert resolve_precision("auto", cpu) == forced
        assert resolve_precision("float32", cpu) == "float32"  # explicit choices are kept
        assert resolve_precision("bfloat16", cpu) == "bfloat16"
    monkeypatch.setenv(PRECISION_ENV, "float16")
    with pytest.raises(InputError, match=PRECISION_ENV):
        resolve_precision("auto", cpu)


@pytest.fixture(scope="module")
def strays_points() -> np.ndarray:
    rng = np.random.default_rng(12)
    return np.concatenate([ball_particles(6000, 0.3, seed=2), rng.uniform(-0.5, 0.5, (20, 3))])


@pytest.mark.parametrize("doubling", [True, False])
def test_bfloat16_paths_agree_within_the_measured_bounds(strays_points, doubling, shipped_model_path) -> None:
    dx = 0.03
    model = fs.load_model(shipped_model_path)
    run = {}
    for precision in ("float32", "bfloat16"):
        params = fs.ReconstructionParams(doubling=doubling, precision=precision)
        a = fs.reconstruct(strays_points, dx, params=params, model=model, threads=1)
        assert a.stats["precision"] == precision
        run[precision] = a
    with reference_kernels():
        ref = fs.reconstruct(
            strays_points, dx, params=fs.ReconstructionParams(doubling=doubling, precision="bfloat16"), model=model
        )
    bf = run["bfloat16"]
    np.testing.assert_array_equal(bf.grid.keys, ref.grid.keys)  # pruning does not depend on precision
    assert float(np.abs(bf.grid.data - ref.grid.data).max()) / dx <= BF16_COMPILED_VS_REFERENCE
    np.testing.assert_array_equal(bf.grid.keys, run["float32"].grid.keys)
    diff = float(np.abs(bf.grid.data - run["float32"].grid.data).max()) / dx
    assert 0 < diff <= BF16_VS_FLOAT32  # it does run in bfloat16, and stays close
