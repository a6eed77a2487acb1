"""The join-spacing search of pipelines/investigations/spray_member.py (issue #25), on stand-in measurements."""

from __future__ import annotations

import pytest

from pipelines.investigations import spray_member as S


@pytest.mark.parametrize("join", [3.1, 2.3, 1.1])
def test_join_spacing_brackets_the_join(monkeypatch, join):
    monkeypatch.setattr(S, "components", lambda method, case, s: 1 if s <= join else 5)
    got = S.join_spacing(None, "line", 4)
    assert abs(got["spacing_dx"] - join) <= got["half_width_dx"] + 1e-12
    assert got["half_width_dx"] <= 0.5 / 16 + 1e-12


def test_join_spacing_is_none_when_never_or_always_one_piece(monkeypatch):
    monkeypatch.setattr(S, "components", lambda method, case, s: 2)
    assert S.join_spacing(None, "line", 2)["spacing_dx"] is None
    monkeypatch.setattr(S, "components", lambda method, case, s: 1)
    assert S.join_spacing(None, "plane", 2)["spacing_dx"] is None


def test_midpoint_join_is_the_sign_change(monkeypatch):
    import pipelines.investigations.line_features as L

    monkeypatch.setattr(L, "midpoint_phi", lambda model, s: s / 2 - 1.2)  # joins below 2.4
    got = S.midpoint_join("stand-in", 5)
    assert abs(got["spacing_dx"] - 2.4) <= got["half_width_dx"] + 1e-12 and got["half_width_dx"] < 0.01
