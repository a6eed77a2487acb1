"""Checkpoints record their input features (issue #25); a mismatch is one clear ModelError."""

from __future__ import annotations

import pytest
import torch

import o3d_fluidsurf as fs
from o3d_fluidsurf.model.checkpoints import load_checkpoint, load_model, save_checkpoint
from o3d_fluidsurf.model.network import FluidSDFNet
from o3d_fluidsurf.model.one_pass import (
    FEATURE_DENSITY,
    FEATURE_MC,
    HEAD_ONE_PASS,
    OnePassSDFNet,
    features_of,
)

SPRAY = (FEATURE_MC, FEATURE_DENSITY)


def test_a_density_network_has_16_inputs_and_records_its_features(tmp_path):
    torch.manual_seed(2)
    net = OnePassSDFNet(16, (4, 8, 8, 16), (16, 8), SPRAY)
    assert net.conv0.in_channels == 16 and net.head == HEAD_ONE_PASS and features_of(net) == SPRAY
    path = save_checkpoint(net, tmp_path / "spray.pt")
    payload = torch.load(path, weights_only=True)
    assert payload["features"] == list(SPRAY) and payload["inputs"] == 16
    back, meta = load_checkpoint(path, HEAD_ONE_PASS)
    assert isinstance(back, OnePassSDFNet) and back.features == SPRAY and meta["features"] == list(SPRAY)
    assert all(torch.equal(v, back.state_dict()[k]) for k, v in net.state_dict().items())
    x = torch.rand(3, 16, 8, 8, 8)
    torch.testing.assert_close(back(x), net(x))


def test_old_checkpoints_have_m_c_and_no_features_field(tmp_path):
    one = save_checkpoint(OnePassSDFNet(8, (4, 8, 8, 16), (16, 8)), tmp_path / "one.pt")
    st = save_checkpoint(FluidSDFNet((4, 8, 8, 16), (16, 8)), tmp_path / "st.pt")
    for path in (one, st):
        assert "features" not in torch.load(path, weights_only=True)  # the same bytes as before issue #25
        model, meta = load_checkpoint(path, None)
        assert meta["features"] == [FEATURE_MC] and features_of(model) == (FEATURE_MC,)
    assert features_of(load_model("v1")) == (FEATURE_MC,)


def _forge(tmp_path, features, inputs=16, head=HEAD_ONE_PASS):
    net = OnePassSDFNet(16, (4, 8, 8, 16), (16, 8), SPRAY)
    path = save_checkpoint(net, tmp_path / "f.pt")
    payload = torch.load(path, weights_only=True)
    payload["features"], payload["inputs"], payload["head"] = features, inputs, head
    torch.save(payload, path)
    return path


@pytest.mark.parametrize(
    "features", [["m_c", "rho_R1"], ["rho_R1.5", "m_c"], ["m_c", "rho_R1.5", "count"], "m_c"], ids=str
)
def test_features_the_engine_does_not_compute_are_one_error_naming_both(tmp_path, features):
    path = _forge(tmp_path, features)
    with pytest.raises(fs.ModelError) as err:
        load_checkpoint(path, None)
    text = str(err.value)
    assert "\n" not in text
    if isinstance(features, list):
        assert "input features (" + ", ".join(repr(f) for f in features) + ")" in text
        assert "the engine computes ('m_c') or ('m_c', 'rho_R1.5') for head 'one_pass'" in text
    with pytest.raises(fs.ModelError):
        fs.reconstruct(torch.rand(50, 3).numpy(), voxel_size=0.1, model=str(path))


def test_the_coarse_and_stagger_heads_compute_m_c_only(tmp_path):
    path = _forge(tmp_path, list(SPRAY), inputs=1, head="one_pass_coarse")
    with pytest.raises(fs.ModelError, match=r"engine computes \('m_c'\) for head 'one_pass_coarse'"):
        load_checkpoint(path, None)
    with pytest.raises(fs.ModelError, match="16 input channels"):
        OnePassSDFNet(8, features=SPRAY)
    with pytest.raises(fs.ModelError, match="engine computes"):
        OnePassSDFNet(1, features=SPRAY)


def test_inputs_must_match_the_features(tmp_path):
    path = _forge(tmp_path, list(SPRAY), inputs=8)
    with pytest.raises(fs.ModelError, match="8 input channels"):
        load_checkpoint(path, None)
