"""Network: dense form against the per-node form, and checkpoint files (SPEC §4)."""

from __future__ import annotations

import itertools
import pickle

import numpy as np
import pytest
import torch

from o3d_fluidsurf.errors import ModelError
from o3d_fluidsurf.inference import run_dense, torch_threads
from o3d_fluidsurf.network import FluidSDFNet, load_checkpoint, load_model, save_checkpoint


@pytest.mark.parametrize("channels,hidden", [((16, 32, 32, 64), (64, 32)), ((4, 8, 8, 16), (16, 8))])
def test_dense_form_equals_per_node_form(channels, hidden):
    torch.manual_seed(0)
    net = FluidSDFNet(channels, hidden).eval()
    x = torch.rand(3, 1, 13, 13, 13) * 1.2
    with torch.no_grad():
        dense = net.dense(x)
        assert dense.shape == (3, 1, 6, 6, 6)
        # every node: its window starts at the output index
        windows = torch.stack(
            [x[b, :, i : i + 8, j : j + 8, k : k + 8] for b in range(3) for i, j, k in itertools.product(range(6), repeat=3)]
        )
        per_node = net(windows).reshape(3, 6, 6, 6)
    torch.testing.assert_close(dense[:, 0], per_node, atol=1e-5, rtol=1e-5)


def test_run_dense_float32_matches_module_and_bf16_is_close():
    torch.manual_seed(1)
    net = FluidSDFNet().eval()
    cells = np.random.default_rng(0).uniform(0, 1, (2, 15, 15, 15)).astype(np.float32)
    ref = net.dense(torch.from_numpy(cells)[:, None]).detach().numpy()[:, 0]
    out = run_dense(net, cells, device=torch.device("cpu"))
    np.testing.assert_allclose(out, ref, atol=1e-6)
    bf = run_dense(net, cells, device=torch.device("cpu"), precision="bfloat16")
    assert np.abs(bf - ref).max() < 0.05


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_inference_form_equals_dense_form(dtype):
    # in-place ReLUs, integer-view pooling and the masked head change no value
    from o3d_fluidsurf.inference import prepare_model

    torch.manual_seed(3)
    net = FluidSDFNet().eval()
    if dtype == torch.bfloat16:
        net = prepare_model(net, "bfloat16", torch.device("cpu"))
    x = (torch.rand(4, 1, 15, 15, 15) * 1.4 - 0.2).to(dtype)  # negative features too: the ReLUs matter
    x[1] = 0.0  # an empty box
    with torch.inference_mode():
        ref = net.dense(x)[:, 0].float()
        full = net.dense_values(x.clone())
        mask = torch.rand(4, 8, 8, 8) < 0.3
        part = net.dense_values(x.clone(), mask)
    torch.testing.assert_close(full, ref, atol=0, rtol=0)
    torch.testing.assert_close(part, ref[mask], atol=1e-6, rtol=1e-6)


def test_pooling_on_integer_view_is_exact():
    from o3d_fluidsurf.network import _max_pool_2_stride_1, _relu_max_pool_2_stride_1

    g = torch.Generator().manual_seed(4)
    for dtype in (torch.float32, torch.bfloat16):
        x = torch.randn(2, 3, 6, 5, 7, generator=g).to(dtype)
        x[0, 0, :2] = -0.0
        x[0, 1] = -torch.rand(6, 5, 7, generator=g).to(dtype)  # all negative: relu gives 0
        got = _relu_max_pool_2_stride_1(x)
        want = torch.relu(_max_pool_2_stride_1(x))
        assert got.dtype == dtype and torch.equal(got, want)
        assert torch.equal(got, torch.relu(torch.nn.functional.max_pool3d(x.float(), 2, 1)).to(dtype))


def test_run_dense_mask_shape_is_checked():
    from o3d_fluidsurf.errors import InputError

    net = FluidSDFNet().eval()
    with pytest.raises(InputError, match="mask must have shape"):
        run_dense(net, np.zeros((2, 15, 15, 15), np.float32), device=torch.device("cpu"), mask=np.ones((2, 7, 8, 8), bool))


def test_threads_context_restores():
    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(2)
    net = FluidSDFNet((4, 8, 8, 16), (16, 8))
    path = save_checkpoint(net, tmp_path / "m.pt", {"epochs": 3, "spec": "tiny", "losses": [0.5, 0.25]})
    back, meta = load_checkpoint(path)
    assert back.channels == (4, 8, 8, 16) and back.hidden == (16, 8)
    assert meta["epochs"] == 3 and meta["losses"] == [0.5, 0.25] and len(meta["sha256"]) == 64
    for (k, v), (k2, v2) in zip(net.state_dict().items(), back.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    assert isinstance(load_model(str(path)), FluidSDFNet)


def test_metadata_must_be_plain(tmp_path):
    with pytest.raises(ModelError, match="metadata"):
        save_checkpoint(FluidSDFNet(), tmp_path / "m.pt", {"x": object()})


def test_corrupt_and_foreign_files_give_clear_errors(tmp_path):
    missing = tmp_path / "nope.pt"
    with pytest.raises(ModelError, match="not found"):
        load_checkpoint(missing)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(ModelError, match="not a readable"):
        load_checkpoint(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ModelError, match="not an o3d_fluidsurf model"):
        load_checkpoint(foreign)
    good = save_checkpoint(FluidSDFNet(), tmp_path / "g.pt")
    payload = torch.load(good, weights_only=True)
    payload["channels"] = [3, 3, 3, 3]
    torch.save(payload, tmp_path / "mismatch.pt")
    with pytest.raises(ModelError, match="do not match"):
        load_checkpoint(tmp_path / "mismatch.pt")
    truncated = tmp_path / "trunc.pt"
    truncated.write_bytes(good.read_bytes()[:500])
    with pytest.raises(ModelError):
        load_checkpoint(truncated)


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_loading_never_executes_code(tmp_path, capsys):
    path = tmp_path / "evil.pt"
    with open(path, "wb") as f:
        pickle.dump({"format": "o3d_fluidsurf-sdfnet", "x": _Evil()}, f)
    with pytest.raises(ModelError):
        load_checkpoint(path)
    assert "pwned" not in capsys.readouterr().out


def test_bad_widths_rejected():
    with pytest.raises(ModelError):
        FluidSDFNet((4, 8, 8), (4, 4))
    with pytest.raises(ModelError):
        load_model(3.5)
