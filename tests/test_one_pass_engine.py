"""The engine's one-pass path (issue #24, item 3): the features the model sees, its values
against the per-node form, the head check, and the staggered path left as it was."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import o3d_fluidsurf as fs
from o3d_fluidsurf.engine import one_pass as engine_one_pass
from o3d_fluidsurf.engine.features import StaggeredFeatures, cell_features, stagger_features
from o3d_fluidsurf.engine.neighbors import particle_density
from o3d_fluidsurf.engine.network_stage import Network, OnePassNetwork
from o3d_fluidsurf.engine.one_pass import prepare_engine_network
from o3d_fluidsurf.errors import ModelError
from o3d_fluidsurf.kernels.runtime import reference_kernels
from o3d_fluidsurf.model.checkpoints import save_checkpoint
from o3d_fluidsurf.model.one_pass import FEATURE_DENSITY, FEATURE_MC, STAGGERS, OnePassSDFNet
from o3d_fluidsurf.structures.blocks import BlockGrid
from tests.conftest import ball_particles

DX = 0.05


@pytest.fixture(scope="module")
def ball() -> np.ndarray:
    return ball_particles(6000, 0.3)


def _net(inputs: int) -> OnePassSDFNet:
    """A random one-pass network: 8 inputs (m_c), 16 (m_c and rho_R1.5, issue #25) or 1 (coarse)."""
    torch.manual_seed(inputs)
    features = (FEATURE_MC, FEATURE_DENSITY) if inputs == 16 else (FEATURE_MC,)
    return OnePassSDFNet(inputs, (8, 16, 16, 32), (32, 16), features).eval()


def _spy(monkeypatch: pytest.MonkeyPatch) -> list:
    """Record every one-pass job's shared context and job (the engine's own features)."""
    seen: list = []
    real = engine_one_pass.run_one_pass_job

    def spy(ctx, job):
        seen.append((ctx, job))
        return real(ctx, job)

    monkeypatch.setattr(engine_one_pass, "run_one_pass_job", spy)
    return seen


def _channel_boxes(feats: StaggeredFeatures, lows: np.ndarray, size: int) -> np.ndarray:
    """What the staggered path's job of each stagger gathers at ``lows``, as channels: m_c of the 8
    staggers, then (a density network, issue #25) their rho_R1.5 boxes."""
    boxes = [feats.stagger(abc).gather_boxes(lows, size) for abc in STAGGERS]
    if feats.density is not None:
        boxes += [BlockGrid(feats.keys, feats.density[abc], feats.fill).gather_boxes(lows, size) for abc in STAGGERS]
    return np.stack(boxes, axis=1)


@pytest.mark.parametrize("density", [False, True])
@pytest.mark.parametrize("compiled", [True, False])
def test_gathered_channels_are_the_staggers_boxes_bit_for_bit(ball, compiled, density):
    u = ball / DX + 20.0
    feats = stagger_features(u, 1.0 / particle_density(u), density=density)
    rng = np.random.default_rng(1)
    lows = rng.integers(int(u.min()) - 12, int(u.max()) + 4, size=(40, 3))
    got = feats.gather_channels(lows, 19, compiled=compiled, parallel=compiled)
    assert got.shape == (40, 16 if density else 8, 19, 19, 19) and got.dtype == np.float32
    # bit for bit (NaN-free features)
    assert np.array_equal(got, _channel_boxes(feats, lows, 19))


def test_coarse_features_are_stagger_000_bit_for_bit(ball):
    u = ball / DX + 20.0
    inv_rho = 1.0 / particle_density(u)
    staggered = stagger_features(u, inv_rho)
    for compiled in (True, False):
        coarse = cell_features(u, inv_rho, blocks=staggered.coords, compiled=compiled)
        s0 = stagger_features(u, inv_rho, blocks=staggered.coords, compiled=compiled).stagger((0, 0, 0))
        assert np.array_equal(coarse.keys, s0.keys)
        assert np.array_equal(coarse.data, s0.data)


@pytest.mark.parametrize("inputs", [8, 16, 1])
def test_engine_feeds_the_staggers_features(ball, inputs, monkeypatch):
    """In a reconstruction, the boxes the jobs read are the staggered path's (or stagger (0, 0, 0)'s)."""
    import o3d_fluidsurf.engine.reconstruct as engine_reconstruct

    seen = _spy(monkeypatch)
    coarse_calls: list = []
    real_cells = engine_reconstruct.cell_features

    def cells_spy(u, inv_rho, **kw):
        out = real_cells(u, inv_rho, **kw)
        coarse_calls.append((u, inv_rho, kw["blocks"], out))
        return out

    monkeypatch.setattr(engine_reconstruct, "cell_features", cells_spy)
    fed: list = []  # the boxes each job hands the network (jobs run one at a time: threads=1)
    real_values = OnePassNetwork.values

    def values_spy(self, big, *args):
        fed.append((len(seen) - 1, np.array(big)))  # the job running now
        return real_values(self, big, *args)

    monkeypatch.setattr(OnePassNetwork, "values", values_spy)
    fs.reconstruct(ball, DX, model=_net(inputs), device="cpu", threads=1)
    assert seen
    if inputs == 1:  # features once, on the coarse lattice: stagger (0, 0, 0)'s, bit for bit
        ((u, inv_rho, blocks, coarse),) = coarse_calls
        assert seen[0][0].feats is coarse
        s0 = stagger_features(u, inv_rho, blocks=blocks).stagger((0, 0, 0))
        assert np.array_equal(coarse.keys, s0.keys) and np.array_equal(coarse.data, s0.data)
        return
    assert not coarse_calls
    assert fed
    for i, boxes in fed:
        ctx, job = seen[i]
        # what the staggered path's job of stagger abc gathers at the same lows, as channels
        assert isinstance(ctx.feats, StaggeredFeatures)
        assert (ctx.feats.density is not None) == (inputs == 16)
        edge = job.members.shape[1] * ctx.tile
        lows, size = job.origins - 4 - ctx.k, edge + 7 + 2 * ctx.k
        want = _channel_boxes(ctx.feats, lows, size)
        known = {w.tobytes() for w in want}
        assert boxes.shape[1:] == want.shape[1:] and all(b.tobytes() in known for b in boxes)


@pytest.mark.parametrize("inputs", [8, 16, 1])
def test_engine_dense_output_matches_per_node_form(ball, inputs, monkeypatch):
    net = _net(inputs)
    seen = _spy(monkeypatch)
    # float32 pinned: this compares two arithmetic paths (bfloat16 has its own tests, test_precision.py)
    surface = fs.reconstruct(ball, DX, model=net, device="cpu", params=fs.ReconstructionParams(precision="float32"))
    assert surface.voxel_size == pytest.approx(DX / 2) and surface.stats["head"] == net.head
    feats = seen[0][0].feats
    g = surface.grid
    blk, i, j, l = np.nonzero(np.abs(g.data) < 0.95 * surface.band)  # inferred, not clamped
    assert blk.size > 100
    pick = np.random.default_rng(0).choice(blk.size, 200, replace=False)
    fine = g.coords[blk[pick]] * g.block + np.stack([i, j, l], 1)[pick]  # local fine nodes
    n, abc = np.floor_divide(fine, 2), fine % 2
    if inputs > 1:
        windows = feats.gather_channels(n - 4, 8)
    else:
        windows = feats.gather_boxes(n - 4, 8)[:, None]
    with torch.no_grad():
        out = net(torch.from_numpy(windows)).numpy()
    k = 4 * abc[:, 0] + 2 * abc[:, 1] + abc[:, 2]
    want = out[np.arange(len(k)), k] * DX
    got = g.data[blk[pick], i[pick], j[pick], l[pick]]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6 * DX)


@pytest.mark.parametrize("inputs", [8, 16])
def test_compiled_and_reference_label_kernels_agree(ball, inputs):
    net = _net(inputs)
    a = fs.reconstruct(ball, DX, model=net, device="cpu")
    with reference_kernels():
        b = fs.reconstruct(ball, DX, model=net, device="cpu")
    assert np.array_equal(a.grid.keys, b.grid.keys)
    np.testing.assert_allclose(a.grid.data, b.grid.data, atol=1e-6)
    assert a.stats["nodes_inferred"] == b.stats["nodes_inferred"]


def test_a_density_network_with_zero_density_weights_is_the_8_input_network(ball):
    # the 16-channel path end to end: the density channels only ever add conv0 terms
    small = _net(8)
    wide = OnePassSDFNet(16, small.channels, small.hidden, (FEATURE_MC, FEATURE_DENSITY)).eval()
    state = small.state_dict()
    weight = torch.zeros_like(wide.conv0.weight)
    weight[:, :8] = state["conv0.weight"]
    wide.load_state_dict({**state, "conv0.weight": weight})
    params = fs.ReconstructionParams(precision="float32")
    a = fs.reconstruct(ball, DX, model=small, device="cpu", params=params)
    b = fs.reconstruct(ball, DX, model=wide, device="cpu", params=params)
    assert np.array_equal(a.grid.keys, b.grid.keys)
    np.testing.assert_allclose(b.grid.data, a.grid.data, atol=1e-6 * DX + 1e-6)
    assert b.stats["nodes_inferred"] == a.stats["nodes_inferred"]
    assert a.stats["features"] == [FEATURE_MC] and b.stats["features"] == [FEATURE_MC, FEATURE_DENSITY]


def test_head_that_does_not_match_the_engine_is_one_model_error(ball, tmp_path):
    path = save_checkpoint(_net(8), tmp_path / "one_pass.pt")
    with pytest.raises(ModelError) as err:
        fs.reconstruct(ball, DX, model=str(path), params=fs.ReconstructionParams(doubling=False), device="cpu")
    msg = str(err.value)
    assert "'one_pass'" in msg and "'stagger'" in msg and str(path) in msg
    with pytest.raises(ModelError, match="'one_pass_coarse'.*'stagger'"):
        fs.reconstruct(ball, DX, model=_net(1), params=fs.ReconstructionParams(doubling=False), device="cpu")
    # a head this library does not know: named, with the heads it reads
    payload = torch.load(path, weights_only=False)
    payload["head"] = "one_pass_x4"
    torch.save(payload, tmp_path / "bogus.pt")
    with pytest.raises(ModelError, match="one_pass_x4.*stagger"):
        fs.reconstruct(ball, DX, model=str(tmp_path / "bogus.pt"), device="cpu")


def test_the_checkpoint_chooses_the_path(random_model, tmp_path):
    params = fs.ReconstructionParams()
    cpu = torch.device("cpu")
    assert isinstance(prepare_engine_network(random_model, params, "float32", cpu), Network)
    path = save_checkpoint(_net(1), tmp_path / "coarse.pt")
    chosen = prepare_engine_network(str(path), params, "float32", cpu)
    assert isinstance(chosen, OnePassNetwork) and chosen.head == "one_pass_coarse" and chosen.inputs == 1


def test_staggered_path_unchanged(ball, random_model):
    """A v1-style model still takes the per-stagger path with band skipping, values as before:
    the same as running the eight staggers without band skipping wherever both infer."""
    s = fs.reconstruct(ball, DX, model=random_model, device="cpu")
    assert s.stats["head"] == "stagger" and "nodes_band_skipped" in s.stats
    plain = fs.reconstruct(ball, DX, model=random_model, params=fs.ReconstructionParams(band_skipping=False))
    assert np.array_equal(s.grid.keys, plain.grid.keys)
    np.testing.assert_array_equal(s.grid.data, plain.grid.data)
