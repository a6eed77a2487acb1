"""Network: dense form against the per-node form, and checkpoint files (docs/method.md §4)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from references import node_windows

from o3d_fluidsurf.errors import ModelError
from o3d_fluidsurf.kernels.runtime import reference_kernels
from o3d_fluidsurf.model.checkpoints import load_checkpoint, load_model, save_checkpoint
from o3d_fluidsurf.model.inference import run_dense, torch_threads
from o3d_fluidsurf.model.network import FluidSDFNet


@pytest.mark.parametrize("channels,hidden", [((16, 32, 32, 64), (64, 32)), ((4, 8, 8, 16), (16, 8))])
def test_dense_form_equals_per_node_form(channels, hidden):
    torch.manual_seed(0)
    net = FluidSDFNet(channels, hidden).eval()
    x = torch.rand(3, 1, 13, 13, 13) * 1.2
    with torch.no_grad():
        dense = net.dense(x)
        assert dense.shape == (3, 1, 6, 6, 6)
        per_node = net(node_windows(x, 6)).reshape(3, 6, 6, 6)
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
    from o3d_fluidsurf.model.inference import prepare_model

    torch.manual_seed(3)
    net = FluidSDFNet().eval()
    if dtype == torch.bfloat16:
        net = prepare_model(net, "bfloat16", torch.device("cpu"))
    x = (torch.rand(4, 1, 15, 15, 15) * 1.4 - 0.2).to(dtype)  # negative features too: the ReLUs matter
    x[1] = 0.0  # an empty box
    with torch.inference_mode():
        ref = net.dense(x)[:, 0].float()
        with reference_kernels():
            full = net.dense_values(x.clone())
        mask = torch.rand(4, 8, 8, 8) < 0.3
        with reference_kernels():
            part = net.dense_values(x.clone(), mask)
    torch.testing.assert_close(full, ref, atol=0, rtol=0)
    # Fewer rows can change how oneDNN blocks linear0's sums; in bfloat16 (emulated where
    # the CPU has no bfloat16 units) that may move its output by one bfloat16 step (2⁻⁸).
    tol = 1e-6 if dtype == torch.float32 else 2e-3
    torch.testing.assert_close(part, ref[mask], atol=tol, rtol=tol)


@pytest.mark.parametrize("shape", [(3, 15, 15, 15), (2, 23, 23, 23), (2, 15, 19, 23)])
def test_compiled_bf16_path_matches_torch_path(shape):
    # the compiled pooling is exact; the compiled head rounds linear1 to bfloat16 and uses
    # a rational tanh: within bfloat16 rounding of the torch path, and unbiased
    from o3d_fluidsurf.model.inference import prepare_network

    torch.manual_seed(5)
    base = load_model()
    net = prepare_network(base, "bfloat16", torch.device("cpu"))
    assert net.head is not None
    cells = torch.rand(shape) * 1.3
    cells[0, :4] = 1.0  # deep inside and empty boxes, as in real tiles
    cells[-1, -4:] = 0.0
    x = cells[:, None].to(torch.bfloat16).contiguous(memory_format=torch.channels_last_3d)
    with torch.inference_mode():
        ref32 = base.dense(cells[:, None])[:, 0]
        torch_bf16 = net.net.dense_values(x)  # no head: torch only
        fast = net.dense_values(x)
        assert fast.shape == torch_bf16.shape and fast.dtype == torch.float32
        mask = torch.rand(fast.shape) < 0.6
        fast_part = net.dense_values(x, mask)
    torch.testing.assert_close(fast_part, fast[mask], atol=0, rtol=0)  # same rows, same values
    d = (fast - torch_bf16).abs()
    assert float(d.max()) < 0.03 and float(d.mean()) < 2e-3
    # as close to the float32 reference as the torch bfloat16 path is
    e_fast, e_torch = (fast - ref32).abs(), (torch_bf16 - ref32).abs()
    assert float(e_fast.mean()) < 1.5 * float(e_torch.mean()) + 1e-4
    assert float(e_fast.max()) < 0.06


@pytest.mark.parametrize("shape", [(3, 15, 15, 15), (2, 23, 23, 23), (2, 15, 19, 23)])
def test_compiled_float32_path_matches_torch_path(shape):
    # float32 (CPUs without bfloat16 units): channels-last trunk, exact pooling, the head's
    # products in float32 and the rational tanh: the reference's values to float rounding
    from o3d_fluidsurf.model.inference import prepare_network

    torch.manual_seed(5)
    base = load_model()
    before = {k: v.clone() for k, v in base.state_dict().items()}
    net = prepare_network(base, "float32", torch.device("cpu"))
    assert net.net is not base and not base.conv1.weight.is_contiguous(memory_format=torch.channels_last_3d)
    assert all(torch.equal(v, base.state_dict()[k]) for k, v in before.items())  # the caller's model untouched
    assert net.head is not None and net.head.dtype == torch.float32
    assert net.net.conv1.weight.is_contiguous(memory_format=torch.channels_last_3d)
    cells = torch.rand(shape) * 1.3
    cells[0, :4] = 1.0
    cells[-1, -4:] = 0.0
    x = cells[:, None].contiguous(memory_format=torch.channels_last_3d)
    with torch.inference_mode():
        ref = base.dense(cells[:, None])[:, 0]
        slow = net.net.dense_values(x)  # no head: torch only
        fast = net.dense_values(x)  # compiled: the trunk's dtype
        mask = torch.rand(fast.shape) < 0.6
        fast_part = net.dense_values(x, mask)
    assert fast.shape == ref.shape and fast.dtype == torch.float32
    # φ/Δx of up to ~3: a few float32 steps apart (the bound is 1e-4 Δx)
    torch.testing.assert_close(slow, ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(fast_part, fast[mask], atol=5e-6, rtol=0)
    # and from float32 boxes with crops (conv0 compiled)
    rng = np.random.default_rng(11)
    boxes = (rng.random((3, 21, 21, 21)) * 1.4).astype(np.float32)
    boxes[0, :6] = 1.0
    k, crop = 2, (4, 8, 8)
    lo = np.array([[0, 0, 0], [4, 0, 4], [2, 3, 1]])
    want = np.zeros((3, 12, 12, 12), bool)
    for s in range(3):
        a, b, c = lo[s]
        want[s, a : a + 4, b : b + 8, c : c + 8] = rng.random((4, 8, 8)) < 0.5
    with torch.inference_mode():
        got = net.dense_values_boxes(boxes, k, lo, want, crop)
        y, _ = net.head.conv0(boxes, k, lo, want, crop)
        assert y.dtype == torch.float32 and y.is_contiguous(memory_format=torch.channels_last_3d)
    cells = np.stack(
        [
            boxes[
                s, k + lo[s, 0] : k + lo[s, 0] + 11, k + lo[s, 1] : k + lo[s, 1] + 15, k + lo[s, 2] : k + lo[s, 2] + 15
            ]
            for s in range(3)
        ]
    )
    sub = np.stack(
        [want[s, lo[s, 0] : lo[s, 0] + 4, lo[s, 1] : lo[s, 1] + 8, lo[s, 2] : lo[s, 2] + 8] for s in range(3)]
    )
    with torch.inference_mode():
        expect = base.dense(torch.from_numpy(cells)[:, None])[:, 0][torch.from_numpy(sub)]
    np.testing.assert_allclose(got, expect.numpy(), rtol=0, atol=1e-5)


def test_float32_head_passes():
    import o3d_fluidsurf.kernels.network as _network

    rng = np.random.default_rng(12)
    h = rng.normal(0, 2, (300, 64)).astype(np.float32)
    bias = rng.normal(0, 1, 64).astype(np.float32)
    out = _network.bias_tanh_f32(h, bias, np.empty_like(h))
    np.testing.assert_allclose(out, np.tanh(h.astype(np.float64) + bias), rtol=0, atol=5e-7)
    w = rng.normal(0, 1, 32).astype(np.float32)
    y = _network.bias_tanh_dot_f32(h[:, :32].copy(), bias[:32].copy(), w, np.float32(0.25), np.empty(300, np.float32))
    np.testing.assert_allclose(y, np.tanh(h[:, :32].astype(np.float64) + bias[:32]) @ w + 0.25, atol=1e-5)


def test_compiled_pooling_is_exact():
    from o3d_fluidsurf.model.network import _relu_max_pool_2_stride_1, _relu_max_pool_compiled

    g = torch.Generator().manual_seed(6)
    for dtype in (torch.bfloat16, torch.float32):
        x = torch.randn(2, 32, 9, 7, 8, generator=g).to(dtype)
        x[0, :3] = -0.0
        x[1, 5] = -torch.rand(9, 7, 8, generator=g).to(dtype)
        for layout in (torch.channels_last_3d, torch.contiguous_format):
            xc = x.contiguous(memory_format=layout)
            got = _relu_max_pool_compiled(xc)
            assert got.dtype == dtype and got.is_contiguous(memory_format=torch.channels_last_3d)
            assert torch.equal(got, _relu_max_pool_2_stride_1(x))


def test_compiled_tanh_and_conversions():
    from references import tanh32_array

    import o3d_fluidsurf.kernels.network as _network

    x = np.linspace(-12.0, 12.0, 400_001).astype(np.float32)
    got = tanh32_array(x, np.empty_like(x))
    assert np.abs(got.astype(np.float64) - np.tanh(x.astype(np.float64))).max() < 4e-7
    assert np.array_equal(got, -tanh32_array(-x, np.empty_like(x)))  # odd
    assert got.max() <= 1.0 and got.min() >= -1.0
    # bias + tanh to bfloat16 rounds like torch's conversion (to nearest, ties to even)
    rng = np.random.default_rng(7)
    h = torch.from_numpy(rng.normal(0, 2, (300, 64)).astype(np.float32)).to(torch.bfloat16)
    bias = rng.normal(0, 1, 64).astype(np.float32)
    out = torch.empty_like(h)
    _network.bias_tanh_bf16(h.view(torch.int16).numpy(), bias, out.view(torch.int16).numpy())
    pre = h.float().numpy() + bias
    want = torch.from_numpy(tanh32_array(pre.ravel(), np.empty(pre.size, np.float32)).reshape(pre.shape))
    assert torch.equal(out, want.to(torch.bfloat16))
    # the last pass: b2 + w · tanh(h + b1), in float32
    h1 = h[:, :32].contiguous()
    w = rng.normal(0, 1, 32).astype(np.float32)
    y = np.empty(300, np.float32)
    _network.bias_tanh_dot_bf16(h1.view(torch.int16).numpy(), bias[:32].copy(), w, np.float32(0.25), y)
    ref = np.tanh(h1.double().numpy() + bias[:32]) @ w + 0.25
    np.testing.assert_allclose(y, ref, atol=1e-5)


def test_compiled_conv0_matches_onednn():
    # relu(conv0) from float32 boxes with crops, against oneDNN's bfloat16 conv0 on the
    # same crops converted by torch
    from o3d_fluidsurf.model.inference import prepare_network
    from o3d_fluidsurf.model.network import _relu_

    net = prepare_network(load_model(), "bfloat16", torch.device("cpu"))
    assert net.head is not None
    rng = np.random.default_rng(9)
    boxes = (rng.random((3, 21, 21, 21)) * 1.4).astype(np.float32)
    boxes[0, :6] = 1.0
    boxes[2, :, :, 10:] = 0.0
    k, crop = 2, (4, 8, 8)
    lo = np.array([[0, 0, 0], [4, 0, 4], [2, 3, 1]])
    want = rng.random((3, 12, 12, 12)) < 0.5
    x, mask = net.head.conv0(boxes, k, lo, want, crop)
    assert x.shape == (3, 16, 10, 14, 14) and x.dtype == torch.bfloat16
    assert x.is_contiguous(memory_format=torch.channels_last_3d)
    for s in range(3):
        a, b, c = (k + lo[s]).tolist()
        cells = torch.from_numpy(boxes[s, a : a + 11, b : b + 15, c : c + 15].copy())[None, None].to(torch.bfloat16)
        with torch.inference_mode():
            ref = _relu_(net.net.conv0(cells.contiguous(memory_format=torch.channels_last_3d)))[0]
        d = (x[s].float() - ref.float()).abs()
        assert float(d.max()) <= float(ref.float().abs().max()) * 2**-8  # at most one bfloat16 step
        assert float((d > 0).float().mean()) < 1e-3
        sl = want[s, lo[s, 0] : lo[s, 0] + 4, lo[s, 1] : lo[s, 1] + 8, lo[s, 2] : lo[s, 2] + 8]
        assert torch.equal(mask[s], torch.from_numpy(sl))
    # and the whole network from the boxes: dense_values on the same crops
    with torch.inference_mode():
        got = net.dense_values_boxes(boxes, k, lo, want, crop)
        cells = np.stack(
            [
                boxes[
                    s,
                    k + lo[s, 0] : k + lo[s, 0] + 11,
                    k + lo[s, 1] : k + lo[s, 1] + 15,
                    k + lo[s, 2] : k + lo[s, 2] + 15,
                ]
                for s in range(3)
            ]
        )
        xc = torch.from_numpy(cells)[:, None].to(torch.bfloat16).contiguous(memory_format=torch.channels_last_3d)
        ref = net.dense_values(xc, mask)
    np.testing.assert_allclose(got, ref.numpy(), rtol=0, atol=2e-2)
    assert float(np.mean(np.abs(got - ref.numpy()))) < 1e-3


def test_compiled_paths_check_shapes():
    # the compiled passes have no bounds checks: wrong shapes must fail before them
    from o3d_fluidsurf.errors import InputError
    from o3d_fluidsurf.model.inference import prepare_network

    net = prepare_network(load_model(), "bfloat16", torch.device("cpu"))
    cells = torch.rand((2, 1, 15, 15, 15)).to(torch.bfloat16).contiguous(memory_format=torch.channels_last_3d)
    for bad in [(1, 2, 2, 2), (2, 8, 8, 8, 1), (4, 8, 8, 8)]:
        with pytest.raises(InputError, match="mask must have shape"):
            net.dense_values(cells, torch.ones(bad, dtype=torch.bool))
    boxes = np.zeros((2, 19, 19, 19), np.float32)
    want = np.zeros((2, 8, 8, 8), bool)
    ok = net.dense_values_boxes(boxes, 2, np.zeros((2, 3), np.int64), want, (8, 8, 8))
    assert ok.shape == (0,)
    with pytest.raises(InputError, match="pass the boxes"):
        net.dense_values_boxes(boxes, 2, np.array([[0, 0, 0], [4, 0, 0]]), want, (8, 8, 8))
    with pytest.raises(InputError, match="pass the boxes"):
        net.dense_values_boxes(boxes, 5, np.zeros((2, 3), np.int64), want, (8, 8, 8))
    with pytest.raises(InputError, match="must agree"):
        net.dense_values_boxes(boxes, 2, np.zeros((3, 3), np.int64), want, (8, 8, 8))


def test_relu_rows_packs_the_selected_rows():
    import o3d_fluidsurf.kernels.network as _network

    g = torch.Generator().manual_seed(8)
    x = torch.randn(37, 64, generator=g).to(torch.bfloat16)
    x[3] = -0.0
    mask = torch.rand(37, generator=g) < 0.5
    n = int(mask.sum())
    out = torch.full((n + 5, 64), 7.0, dtype=torch.bfloat16)  # padding rows must come back zero
    got = _network.relu_rows(x.view(torch.int16).numpy(), mask.numpy(), out.view(torch.int16).numpy())
    assert got == n
    assert torch.equal(out[:n], torch.relu(x[mask]))
    assert torch.equal(out[n:], torch.zeros(5, 64, dtype=torch.bfloat16))
    # an empty mask takes every row
    every = torch.empty((40, 64), dtype=torch.bfloat16)
    assert _network.relu_rows(x.view(torch.int16).numpy(), np.zeros(0, np.bool_), every.view(torch.int16).numpy()) == 37
    assert torch.equal(every[:37], torch.relu(x)) and not every[37:].view(torch.int16).any()


def test_pooling_on_integer_view_is_exact():
    from o3d_fluidsurf.model.network import _relu_max_pool_2_stride_1, max_pool_2_stride_1

    g = torch.Generator().manual_seed(4)
    for dtype in (torch.float32, torch.bfloat16):
        x = torch.randn(2, 3, 6, 5, 7, generator=g).to(dtype)
        x[0, 0, :2] = -0.0
        x[0, 1] = -torch.rand(6, 5, 7, generator=g).to(dtype)  # all negative: relu gives 0
        got = _relu_max_pool_2_stride_1(x)
        want = torch.relu(max_pool_2_stride_1(x))
        assert got.dtype == dtype and torch.equal(got, want)
        assert torch.equal(got, torch.relu(torch.nn.functional.max_pool3d(x.float(), 2, 1)).to(dtype))


def test_run_dense_mask_shape_is_checked():
    from o3d_fluidsurf.errors import InputError

    net = FluidSDFNet().eval()
    with pytest.raises(InputError, match="mask must have shape"):
        run_dense(
            net, np.zeros((2, 15, 15, 15), np.float32), device=torch.device("cpu"), mask=np.ones((2, 7, 8, 8), bool)
        )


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


def test_run_dense_takes_a_device_name_and_read_only_views():
    import warnings

    net = FluidSDFNet().eval()
    big = np.random.default_rng(8).uniform(0, 1, (2, 17, 17, 17)).astype(np.float32)
    big.flags.writeable = False
    view = big[:, 1:16, 1:16, 1:16]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = run_dense(net, view, device="cpu", precision="bfloat16")
    ref = run_dense(net, np.ascontiguousarray(view), device=torch.device("cpu"), precision="bfloat16")
    assert out.shape == (2, 8, 8, 8)
    np.testing.assert_array_equal(out, ref)
