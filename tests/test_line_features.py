"""The line-of-particles feature probe (pipelines/investigations/line_features.py)."""

from __future__ import annotations

import pytest

from pipelines.investigations.line_features import feature_profile


@pytest.mark.parametrize("s", [1.5, 2.5, 4.0])
def test_partition_of_unity_on_the_axis_through_a_particle(s):
    # every particle within R of the middle one has the same density: m = ρ/ρ = 1 exactly
    through_particle, _ = feature_profile(s, (0.0,))
    assert through_particle[0] == pytest.approx(1.0, abs=1e-12)


def test_midpoint_is_empty_beyond_twice_the_kernel_radius():
    _, mid = feature_profile(6.5, (0.0, 1.0))
    assert mid.tolist() == [0.0, 0.0]


def test_profile_falls_off_the_axis():
    a, b = feature_profile(2.0)
    assert all(x > y for x, y in zip(a, a[1:])) and all(x > y for x, y in zip(b, b[1:]))


def test_unnormalised_sum_has_the_shepard_features_contrast():
    # on the line every particle near the middle has the same ρ_p, so Σ W is m_c times it
    from pipelines.investigations.line_features import candidate_profile, contrast

    m = contrast(*candidate_profile("m_c", 2.0))
    rho = contrast(*candidate_profile("rho_c", 2.0))
    assert rho == pytest.approx(m, rel=1e-9)
    assert m < 0.06


def test_small_support_sees_the_spacing_and_count_flickers():
    from pipelines.investigations.line_features import candidate_profile, contrast, sampling_steadiness

    assert contrast(*candidate_profile("rho_R1.5", 2.0)) > 0.5
    assert contrast(*candidate_profile("rho_R1.5", 1.5)) > 10 * contrast(*candidate_profile("m_c", 1.5))
    assert sampling_steadiness("count", trials=64)[1] == 1.0  # a cell face crossed: a step of the whole value
    assert sampling_steadiness("rho_R1.5", trials=64)[1] < 0.05
