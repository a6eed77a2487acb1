"""The polynomial regulariser's matrix K (docs/method.md §8)."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from training.loss import OFFSETS, SDFLoss, projection_K


def test_K_is_a_symmetric_idempotent_projection_of_rank_17():
    K = projection_K()
    assert K.shape == (27, 27)
    np.testing.assert_allclose(K, K.T, atol=1e-12)
    np.testing.assert_allclose(K @ K, K, atol=1e-12)
    assert np.linalg.matrix_rank(K, tol=1e-9) == 17
    assert np.trace(K) == np.float64(np.trace(K)) and abs(np.trace(K) - 17) < 1e-9


@settings(max_examples=30, deadline=None)
@given(coef=st.lists(st.floats(-5, 5), min_size=10, max_size=10))
def test_K_annihilates_quadratics(coef):
    x, y, z = OFFSETS.T
    c = coef
    q = (
        c[0] * x * x
        + c[1] * x * y
        + c[2] * x * z
        + c[3] * y * y
        + c[4] * y * z
        + c[5] * z * z
        + c[6] * x
        + c[7] * y
        + c[8] * z
        + c[9]
    )
    assert np.abs(projection_K() @ q).max() < 1e-9 * (1 + np.abs(q).max())


def test_K_penalises_cubic_noise():
    # x³ = x on {−1, 0, 1}, so take xyz: cubic and outside the quadratic span
    x, y, z = OFFSETS.T
    n = x * y * z
    assert n @ projection_K() @ n > 0.1


def test_loss_terms():
    loss = SDFLoss(lam=2.0)
    phi = torch.randn(5, 27)
    target = torch.randn(5, 27)
    data, reg = loss.terms(phi, target)
    torch.testing.assert_close(data, ((phi - target) ** 2).sum(1).mean())
    K = torch.from_numpy(projection_K()).float()
    torch.testing.assert_close(reg, torch.einsum("bi,ij,bj->b", phi, K, phi).mean())
    torch.testing.assert_close(loss(phi, target), data + 2.0 * reg)
