"""The one-pass network (issue #24): forms, stagger conventions, checkpoints and heads, the fine K."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from references import node_windows

from o3d_fluidsurf.engine.features import stagger_features
from o3d_fluidsurf.engine.neighbors import particle_density
from o3d_fluidsurf.errors import ModelError
from o3d_fluidsurf.model.checkpoints import FORMAT_VERSION_HEAD, load_checkpoint, load_model, save_checkpoint
from o3d_fluidsurf.model.network import FluidSDFNet, dense_macs
from o3d_fluidsurf.model.one_pass import (
    HEAD_ONE_PASS,
    HEAD_ONE_PASS_COARSE,
    HEAD_STAGGER,
    STAGGERS,
    OnePassSDFNet,
    deinterleave,
    head_of,
    interleave,
    one_pass_dense_macs,
    stagger_channels,
)
from training.loss import FINE_OFFSETS, OnePassLoss, fine_K, projection_K, vandermonde

WIDTHS = [((16, 32, 32, 64), (64, 32)), ((8, 16, 16, 32), (32, 16))]


@pytest.mark.parametrize("inputs", [8, 1])
@pytest.mark.parametrize("channels,hidden", WIDTHS)
def test_dense_form_equals_per_node_form(inputs, channels, hidden):
    torch.manual_seed(0)
    net = OnePassSDFNet(inputs, channels, hidden).eval()
    x = torch.rand(2, inputs, 12, 12, 12) * 1.2
    with torch.no_grad():
        dense = net.dense(x)
        assert dense.shape == (2, 8, 5, 5, 5)
        per_node = net(node_windows(x, 5))  # (B·125, 8)
        assert per_node.shape == (250, 8)
        per_node = per_node.reshape(2, 5, 5, 5, 8).permute(0, 4, 1, 2, 3)
    torch.testing.assert_close(dense, per_node, atol=1e-5, rtol=1e-5)


def test_widths_differ_from_fluidsdfnet_only_at_conv0_and_linear2():
    one, ref = OnePassSDFNet(8), FluidSDFNet()
    a, b = one.state_dict(), ref.state_dict()
    assert a.keys() == b.keys()
    changed = {k for k in a if a[k].shape != b[k].shape}
    assert changed == {"conv0.weight", "linear2.weight", "linear2.bias"}
    assert a["conv0.weight"].shape == (16, 8, 2, 2, 2) and a["linear2.weight"].shape == (8, 32)
    assert OnePassSDFNet(1).state_dict()["conv0.weight"].shape == (16, 1, 2, 2, 2)
    assert head_of(one) == HEAD_ONE_PASS and head_of(OnePassSDFNet(1)) == HEAD_ONE_PASS_COARSE
    assert head_of(ref) == HEAD_STAGGER
    with pytest.raises(ModelError, match="8 input channels"):
        OnePassSDFNet(2)


@pytest.mark.parametrize("edge,bound", [(15, 1.09), (39, 1.05)])
def test_macs_per_coarse_node_are_a_few_percent_above_one_stagger_pass(edge, bound):
    # conv0 (8× wider input) and linear2 (8 outputs) are ~3 % of a pass on large boxes
    # (+896 and +224 of ~35,000 MACs per node); conv0 runs on more positions of a small box
    box = (edge,) * 3  # 15: a tile of 8³ nodes; 39: a region of 32³
    one = sum(one_pass_dense_macs(8, (16, 32, 32, 64), (64, 32), box).values())
    stagger = sum(dense_macs((16, 32, 32, 64), (64, 32), box).values())
    assert 1.0 < one / stagger < bound  # instead of 8 passes


def test_interleave_puts_output_k_on_fine_node_2n_plus_stagger():
    v = torch.arange(2 * 8 * 2 * 3 * 4, dtype=torch.float32).reshape(2, 8, 2, 3, 4)
    fine = interleave(v)
    assert fine.shape == (2, 4, 6, 8)
    for k, (a, b, c) in enumerate(STAGGERS):
        assert k == 4 * a + 2 * b + c
        torch.testing.assert_close(fine[:, a::2, b::2, c::2], v[:, k], atol=0, rtol=0)
    torch.testing.assert_close(deinterleave(fine), v, atol=0, rtol=0)
    assert STAGGERS == tuple(np.ndindex(2, 2, 2))


def test_stagger_channels_are_bit_identical_to_each_stagger_pass_input():
    rng = np.random.default_rng(3)
    u = rng.uniform(0.0, 14.0, (600, 3))
    feats = stagger_features(u, 1.0 / particle_density(u))
    lows = rng.integers(-6, 12, (7, 3))
    boxes = stagger_channels(feats, lows, 11)
    assert boxes.shape == (7, 8, 11, 11, 11) and boxes.dtype == np.float32 and boxes.max() > 0.5
    for k, abc in enumerate(STAGGERS):
        np.testing.assert_array_equal(boxes[:, k], feats.stagger(abc).gather_boxes(lows, 11))
    coarse = stagger_channels(feats, lows, 11, inputs=1)
    np.testing.assert_array_equal(coarse[:, 0], feats.stagger((0, 0, 0)).gather_boxes(lows, 11))
    # the engine's data layout: channel k is data[a, b, c]
    assert np.shares_memory(feats.stagger(STAGGERS[5]).data, feats.data[1, 0, 1])


# --------------------------------------------------------------------------- checkpoints and heads


@pytest.mark.parametrize("inputs,head", [(8, HEAD_ONE_PASS), (1, HEAD_ONE_PASS_COARSE)])
def test_one_pass_checkpoint_round_trip_records_the_head(tmp_path, inputs, head):
    torch.manual_seed(1)
    net = OnePassSDFNet(inputs, (4, 8, 8, 16), (16, 8))
    path = save_checkpoint(net, tmp_path / "m.pt", {"spec": "tiny_onepass"})
    payload = torch.load(path, weights_only=True)
    assert payload["version"] == FORMAT_VERSION_HEAD and payload["head"] == head and payload["inputs"] == inputs
    back, meta = load_checkpoint(path, head)
    assert isinstance(back, OnePassSDFNet) and back.inputs == inputs and meta["head"] == head
    assert back.channels == (4, 8, 8, 16) and back.hidden == (16, 8)
    assert all(torch.equal(v, back.state_dict()[k]) for k, v in net.state_dict().items())
    assert isinstance(load_model(str(path), head=head), OnePassSDFNet)
    assert isinstance(load_checkpoint(path, None)[0], OnePassSDFNet)


def test_stagger_checkpoints_stay_version_1_and_load_as_before(tmp_path):
    path = save_checkpoint(FluidSDFNet((4, 8, 8, 16), (16, 8)), tmp_path / "s.pt")
    payload = torch.load(path, weights_only=True)
    assert payload["version"] == 1 and "head" not in payload and "inputs" not in payload
    model, meta = load_checkpoint(path)
    assert isinstance(model, FluidSDFNet) and meta["head"] == HEAD_STAGGER
    shipped = load_model()  # the default member, a version-1 file
    assert isinstance(shipped, FluidSDFNet)


def test_head_mismatch_is_one_clear_error_naming_both(tmp_path):
    one = save_checkpoint(OnePassSDFNet(8, (4, 8, 8, 16), (16, 8)), tmp_path / "one.pt")
    stagger = save_checkpoint(FluidSDFNet((4, 8, 8, 16), (16, 8)), tmp_path / "st.pt")
    # the engine's call (load_model(model)) runs the per-stagger path only
    with pytest.raises(ModelError, match=r"head 'one_pass' .*expects head 'stagger'"):
        load_model(str(one))
    with pytest.raises(ModelError, match=r"head 'one_pass' .*expects head 'stagger'"):
        load_checkpoint(one)
    with pytest.raises(ModelError, match=r"head 'stagger' .*expects head 'one_pass_coarse'"):
        load_checkpoint(stagger, HEAD_ONE_PASS_COARSE)
    with pytest.raises(ModelError, match=r"head 'one_pass' .*expects head 'one_pass_coarse'"):
        load_model(str(one), head=HEAD_ONE_PASS_COARSE)
    with pytest.raises(ModelError, match=r"OnePassSDFNet given has head 'one_pass'"):
        load_model(OnePassSDFNet(8))
    with pytest.raises(ModelError, match=r"shipped model 'v1' has head 'stagger'"):
        load_model("v1", head=HEAD_ONE_PASS)
    # a file whose head and version disagree is refused
    payload = torch.load(one, weights_only=True)
    payload["head"] = "eight_heads"
    torch.save(payload, tmp_path / "odd.pt")
    with pytest.raises(ModelError, match="unknown network head"):
        load_checkpoint(tmp_path / "odd.pt", None)


# --------------------------------------------------------------------------- the fine K


def test_fine_K_is_the_quadratic_residual_on_the_6_cubed_lattice():
    assert FINE_OFFSETS.shape == (216, 3)
    f = np.arange(6)
    idx = (36 * f[:, None, None] + 6 * f[None, :, None] + f[None, None, :]).reshape(-1)
    np.testing.assert_array_equal(idx, np.arange(216))  # order [x, y, z] of the fine lattice
    np.testing.assert_array_equal(FINE_OFFSETS[6 * 2 + 3], [-1.0, 0.0, 0.5])
    K = fine_K("fine")
    np.testing.assert_allclose(K, K.T, atol=1e-12)
    np.testing.assert_allclose(K @ K, K, atol=1e-10)
    assert np.linalg.matrix_rank(K) == 206
    A = vandermonde(FINE_OFFSETS)
    rng = np.random.default_rng(0)
    np.testing.assert_allclose(K @ (A @ rng.normal(size=10)), 0.0, atol=1e-10)


def test_per_stagger_K_is_the_27_point_K_and_leaves_stagger_offsets_free():
    K = fine_K("stagger")
    assert np.linalg.matrix_rank(K) == 8 * 17
    f = np.arange(6)
    for a, b, c in STAGGERS:
        idx = (36 * f[a::2][:, None, None] + 6 * f[b::2][None, :, None] + f[c::2][None, None, :]).reshape(-1)
        np.testing.assert_allclose(K[np.ix_(idx, idx)], projection_K(), atol=1e-12)
    # an odd-even pattern (a constant per stagger) costs nothing per stagger, but on the fine lattice it does
    parity = ((FINE_OFFSETS * 2).astype(int) % 2).sum(axis=1) % 2
    checker = np.where(parity == 1, 0.1, -0.1)
    assert abs(checker @ K @ checker) < 1e-12
    assert checker @ fine_K("fine") @ checker > 0.5 * (checker @ checker)
    loss = OnePassLoss(1.0, "fine")
    phi = torch.zeros(3, 216)
    d, r = loss.terms(phi, torch.ones(3, 216))
    assert float(d) == pytest.approx(216.0) and float(r) == 0.0
    with pytest.raises(ValueError, match="unknown K mode"):
        fine_K("both")
