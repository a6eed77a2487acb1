"""Stage 5: the network (SPEC §4), its dense form, and checkpoint files.

A checkpoint is a ``torch.save`` of plain tensors, numbers and strings only, read back
with ``torch.load(weights_only=True)``: loading a model file never executes code.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import os
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .errors import InputError, ModelError

__all__ = ["FluidSDFNet", "dense_macs", "save_checkpoint", "load_checkpoint", "load_model", "default_model_path"]

FORMAT = "o3d_fluidsurf-sdfnet"
FORMAT_VERSION = 1
WINDOW = 8  # cells per axis in one node's feature window
_HEAD_ROWS = 1024  # granularity of the masked head's row count (see FluidSDFNet.dense_values)
SHRINK = WINDOW - 1  # the dense form maps L cells to L − 7 nodes per axis


class FluidSDFNet(nn.Module):
    """Per-node SDF network: an 8³ feature window → ``φ_n / Δx``.

    Parameters
    ----------
    channels : (C0, C1, C2, C3), widths of conv0..conv3.
    hidden : (H0, H1), widths of linear0 and linear1.
    """

    def __init__(self, channels: Sequence[int] = (16, 32, 32, 64), hidden: Sequence[int] = (64, 32)) -> None:
        super().__init__()
        channels = tuple(int(c) for c in channels)
        hidden = tuple(int(h) for h in hidden)
        if len(channels) != 4 or len(hidden) != 2 or min(channels + hidden) < 1:
            raise ModelError(f"channels must be 4 and hidden 2 positive widths, got {channels} and {hidden}")
        self.channels = channels
        self.hidden = hidden
        c0, c1, c2, c3 = channels
        h0, h1 = hidden
        self.conv0 = nn.Conv3d(1, c0, 2)
        self.conv1 = nn.Conv3d(c0, c1, 2)
        self.conv2 = nn.Conv3d(c1, c2, 2)
        self.conv3 = nn.Conv3d(c2, c3, 2)
        self.linear0 = nn.Linear(c3, h0)
        self.linear1 = nn.Linear(h0, h1)
        self.linear2 = nn.Linear(h1, 1)

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        """Per-node form: ``(B, 1, 8, 8, 8)`` windows → ``(B, 1)`` values ``φ/Δx``."""
        x = F.relu(self.conv0(windows))
        x = self.conv1(x)
        x = F.relu(F.max_pool3d(x, 2, 2))
        x = F.relu(self.conv2(x))
        x = F.relu(self.conv3(x))
        return self._head(x.flatten(1))

    def dense(self, cells: torch.Tensor) -> torch.Tensor:
        """Dense (shift-and-stitch) form on blocks of cells.

        ``(B, 1, L, L, L)`` features → ``(B, 1, L−7, L−7, L−7)``; output ``u`` is the
        node whose window starts at cell ``u`` (node ``u + 4``). Same weights and the
        same arithmetic as :meth:`forward`, for every node at once.
        """
        x = F.relu(self.conv0(cells))
        x = self.conv1(x)
        x = F.relu(_max_pool_2_stride_1(x))
        x = F.relu(F.conv3d(x, self.conv2.weight, self.conv2.bias, dilation=2))
        x = F.relu(F.conv3d(x, self.conv3.weight, self.conv3.bias, dilation=2))
        y = self._head(x.movedim(1, -1))  # linear layers act on channels, i.e. 1×1×1 convs
        return y.movedim(-1, 1)

    def dense_values(
        self, cells: torch.Tensor, mask: torch.Tensor | None = None, *, compiled: bool | None = None
    ) -> torch.Tensor:
        """:meth:`dense` for inference only: the same values, computed with less memory traffic.

        ReLUs and the pooling's maxima taken in place on the integer view of the
        activations (exact, see :func:`_relu_max_pool_2_stride_1`) and, with ``mask``,
        the head (a per-node function of the trunk's channels) only on the nodes asked
        for. Not differentiable: train with :meth:`dense`.

        Parameters
        ----------
        cells : (B, 1, L, L, L) features (float32, or bfloat16 for a converted trunk).
        mask : (B, L−7, L−7, L−7) bool or None.
        compiled : bool or None. The compiled path (:class:`CompiledHead`): the
            pooling in one pass (exact) and the head as two matrix products in the
            trunk's dtype with compiled bias, tanh and output passes (in bfloat16 within
            its rounding of the torch path, in float32 within ~10⁻⁶; tested). None: when
            the model was prepared for it (:func:`o3d_fluidsurf.inference.prepare_model`
            on the CPU with numba) and ``cells`` has the trunk's dtype. False: torch
            only, the reference.

        Returns
        -------
        (B, L−7, L−7, L−7) float32 ``φ/Δx``, or ``(mask.sum(),)`` in the order of
        ``mask.nonzero()`` when a mask is given.
        """
        head = getattr(self, "compiled_head", None)
        if compiled is None:
            compiled = head is not None and cells.dtype == head.dtype and cells.device.type == "cpu"
        if compiled and head is None:
            raise ModelError("compiled=True needs a model from prepare_model(model, precision, cpu) with numba installed")
        x = _relu_(self.conv0(cells))
        if compiled:
            return self._compiled_after_conv0(x, mask)
        x = _relu_max_pool_2_stride_1(self.conv1(x))
        x = _relu_(F.conv3d(x, self.conv2.weight, self.conv2.bias, dilation=2))
        x = F.conv3d(x, self.conv3.weight, self.conv3.bias, dilation=2)
        x = _relu_(x).movedim(1, -1)  # (B, n, n, n, C): channels last for the per-node head
        rows = None
        if mask is not None:
            x = x[mask]
            rows = x.shape[0]
            # Row counts rounded up to a multiple of _HEAD_ROWS: oneDNN builds and caches a
            # matmul primitive per shape, and one per distinct count held ~0.4 GB after a
            # 1 M-particle run (measured); padding rows are computed and dropped.
            padded = head_rows(rows)
            if padded != rows:
                x = torch.cat([x, x.new_zeros(padded - rows, x.shape[1])])
        x = torch.tanh_(self.linear0(x).to(self.linear1.weight.dtype))
        x = torch.tanh_(self.linear1(x))
        out = self.linear2(x)[..., 0].float()
        return out if rows is None else out[:rows]

    def _compiled_after_conv0(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        x = _relu_max_pool_compiled(self.conv1(x))
        x = _relu_(F.conv3d(x, self.conv2.weight, self.conv2.bias, dilation=2))
        x = F.conv3d(x, self.conv3.weight, self.conv3.bias, dilation=2)
        return self.compiled_head(x, mask)  # it applies conv3's ReLU

    def dense_values_boxes(
        self, boxes: np.ndarray, k: int, lo: np.ndarray, want: np.ndarray, crop: Sequence[int]
    ) -> np.ndarray:
        """:meth:`dense_values` (compiled path, bfloat16 or float32) on crops of float32 feature boxes.

        conv0 and its ReLU run as one compiled pass from the float32 features
        (:class:`CompiledHead`), which also cuts the crops; the rest as in
        :meth:`dense_values`. Within the trunk dtype's rounding of it (tested).

        Parameters
        ----------
        boxes : (S, E, E, E) float32 features; box ``s``'s crop is its cells
            ``k + lo[s] + [0, crop + 7)``.
        lo : (S, 3) int64; want : (S, e, e, e) bool, the nodes asked for in each box
            (all inside the crops); crop : (3,) nodes per axis.

        Returns
        -------
        (want.sum(),) float32 ``φ/Δx`` in the order of ``want.nonzero()``.
        """
        head = getattr(self, "compiled_head", None)
        if head is None:
            raise ModelError("dense_values_boxes needs a model from prepare_model(model, precision, cpu) with numba installed")
        with torch.inference_mode():
            x, mask = head.conv0(boxes, k, lo, want, crop)
            return self._compiled_after_conv0(x, mask).numpy()

    def _head(self, x: torch.Tensor) -> torch.Tensor:
        # A bfloat16 trunk hands over to a float32 head here (see inference.prepare_model):
        # tanh is ~3× cheaper in float32 on the CPU, and the output more accurate.
        x = torch.tanh(self.linear0(x).to(self.linear1.weight.dtype))
        x = torch.tanh(self.linear1(x))
        return self.linear2(x)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def _max_pool_2_stride_1(x: torch.Tensor) -> torch.Tensor:
    """``max_pool3d(x, 2, stride=1)`` as three pairwise maxima (exact; ~3× faster on CPU)."""
    x = torch.maximum(x[:, :, :-1], x[:, :, 1:])
    x = torch.maximum(x[:, :, :, :-1], x[:, :, :, 1:])
    return torch.maximum(x[..., :-1], x[..., 1:])


def _relu_max_pool_compiled(x: torch.Tensor) -> torch.Tensor:
    """:func:`_relu_max_pool_2_stride_1` in one compiled pass over a channels-last tensor (exact)."""
    from . import _kernels

    as_int = _INT_VIEW[x.dtype]
    cl = x.permute(0, 2, 3, 4, 1).contiguous()  # no copy when x is channels-last
    b, X, Y, Z, c = cl.shape
    out = torch.empty((b, X - 1, Y - 1, Z - 1, c), dtype=as_int)
    _kernels.relu_max_pool(cl.view(as_int).numpy(), out.numpy())
    return out.view(x.dtype).permute(0, 4, 1, 2, 3)


class CompiledHead:
    """The head of a bfloat16 or float32 model, for :meth:`FluidSDFNet.dense_values` with ``compiled``.

    torch runs the head as seven passes over the nodes (the masked row gather, linear0,
    the conversion to float32, tanh, linear1, tanh, linear2), and the small float32
    products are slow on the CPU. Here: conv3's ReLU and the gather of the rows of the
    nodes asked for are one compiled pass (it was three: torch's ReLU, an index list
    and index_select; the head now takes ~0.8× the time on 100 jobs captured at 1 M
    particles); linear0 and linear1 are plain bfloat16
    products (AMX); their bias and tanh (a rational approximation, |error| < 4·10⁻⁷)
    are one compiled pass each, the second one ending in linear2's dot product in
    float32.
    Against the torch path this also rounds linear1's weights and inputs to bfloat16.

    A float32 model (the path of CPUs without bfloat16 units) gets the same passes in
    float32: there torch's tanh took 2.4–5 ns per value (AVX2, one thread, measured),
    ours ~1.5, and the head was the largest layer of the network. It differs from the
    torch path only by the rational tanh and the order of sums.

    Built by :func:`o3d_fluidsurf.inference.prepare_model` from the model's weights
    at that moment (inference only: later changes to the weights are not seen).
    """

    def __init__(self, model: "FluidSDFNet") -> None:
        # the trunk's dtype, as prepare_model left it, is the head's
        dt = model.conv3.weight.dtype
        if dt not in (torch.bfloat16, torch.float32):
            raise ModelError(f"CompiledHead needs a bfloat16 or float32 trunk, got {dt}")
        self.dtype = dt
        with torch.no_grad():
            self.w0t = model.linear0.weight.detach().to(dt).t().contiguous()
            self.b0 = model.linear0.bias.detach().float().numpy().copy()
            self.w1t = model.linear1.weight.detach().to(dt).t().contiguous()
            self.b1 = model.linear1.bias.detach().float().numpy().copy()
            self.w2 = model.linear2.weight.detach()[0].float().numpy().copy()
            self.b2 = np.float32(model.linear2.bias.detach().float().item())
            # conv0 for dense_values_boxes: (8 taps in (dx, dy, dz) order, C0), in the trunk's dtype
            w = model.conv0.weight.detach().to(dt)[:, 0]
            self.w_conv0 = w.permute(1, 2, 3, 0).reshape(8, -1).float().numpy().copy()
            self.b_conv0 = model.conv0.bias.detach().to(dt).float().numpy().copy()

    def conv0(
        self, boxes: np.ndarray, k: int, lo: np.ndarray, want: np.ndarray, crop: Sequence[int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``relu(conv0)`` of the crops (see :meth:`FluidSDFNet.dense_values_boxes`) →
        ((S, C0, cx + 6, cy + 6, cz + 6) channels-last in the trunk's dtype, (S, cx, cy, cz) bool mask)."""
        from . import _kernels

        cx, cy, cz = (int(v) for v in crop)
        s, c0 = boxes.shape[0], self.w_conv0.shape[1]
        lo = np.asarray(lo, np.int64).reshape(-1, 3)
        # the compiled pass has no bounds checks: every crop must lie in its box and in want
        if boxes.ndim != 4 or want.ndim != 4 or lo.shape[0] != s or want.shape[0] != s or min(cx, cy, cz) < 1:
            raise InputError(
                f"boxes (S, E, E, E), want (S, e, e, e) and lo (S, 3) must agree, got {boxes.shape}, {want.shape}, {lo.shape}"
            )
        need = np.asarray([cx, cy, cz]) + lo
        if s and (lo.min() < 0 or (need > np.asarray(want.shape[1:])).any() or (k + need + SHRINK > np.asarray(boxes.shape[1:])).any()):
            raise InputError(f"crops {crop} at offsets lo (k = {k}) pass the boxes {boxes.shape[1:]} or want {want.shape[1:]}")
        out = torch.empty((s, cx + SHRINK - 1, cy + SHRINK - 1, cz + SHRINK - 1, c0), dtype=self.dtype)
        mask = np.empty((s, cx, cy, cz), np.bool_)
        if self.dtype == torch.bfloat16:
            kernel, dst = _kernels.conv0_relu_bf16, out.view(torch.int16).numpy()
        else:
            kernel, dst = _kernels.conv0_relu_f32, out.numpy()
        kernel(
            np.ascontiguousarray(boxes, np.float32), int(k), np.ascontiguousarray(lo),
            np.ascontiguousarray(want, np.bool_), self.w_conv0, self.b_conv0, dst, mask,
        )
        return out.permute(0, 4, 1, 2, 3), torch.from_numpy(mask)

    def __call__(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """conv3's output before its ReLU, ``(B, C3, n, n, n)`` in the trunk's dtype → φ/Δx (float32)."""
        from . import _kernels

        b, c3 = x.shape[0], x.shape[1]
        nodes = x.shape[2:]
        flat = x.permute(0, 2, 3, 4, 1).reshape(-1, c3)  # a view when x is channels-last
        if mask is None:
            pick = np.zeros(0, np.bool_)
            n = flat.shape[0]
        else:
            if tuple(mask.shape) != (b,) + tuple(nodes):
                # the compiled pass reads one flag per node: anything else would read past it
                raise InputError(f"mask must have shape {(b,) + tuple(nodes)} (one flag per node), got {tuple(mask.shape)}")
            pick = np.ascontiguousarray(mask.reshape(-1).cpu().numpy(), np.bool_)
            n = int(np.count_nonzero(pick))
        # conv3's ReLU and the selection of the rows in one pass, into rows rounded up
        # to one matmul shape per 1024 (see dense_values); the padding rows are zero
        as_int = _INT_VIEW[self.dtype]
        g = torch.empty((head_rows(n), c3), dtype=self.dtype)
        _kernels.relu_rows(flat.view(as_int).numpy(), pick, g.view(as_int).numpy())
        h = torch.mm(g, self.w0t)
        out = np.empty(g.shape[0], np.float32)
        t = torch.empty_like(h)  # not in place: aliased, the float32 pass ran 3× slower (measured)
        if self.dtype == torch.bfloat16:
            _kernels.bias_tanh_bf16(h.view(torch.int16).numpy(), self.b0, t.view(torch.int16).numpy())
            h1 = torch.mm(t, self.w1t)
            _kernels.bias_tanh_dot_bf16(h1.view(torch.int16).numpy(), self.b1, self.w2, self.b2, out)
        else:
            _kernels.bias_tanh_f32(h.numpy(), self.b0, t.numpy())
            h1 = torch.mm(t, self.w1t)
            _kernels.bias_tanh_dot_f32(h1.numpy(), self.b1, self.w2, self.b2, out)
        phi = torch.from_numpy(out[:n])
        return phi if mask is not None else phi.reshape((b,) + tuple(nodes))


def head_rows(nodes: int) -> int:
    """Rows the head of :meth:`FluidSDFNet.dense_values` runs on for ``nodes`` masked nodes
    (rounded up to a multiple of 1024; see there)."""
    return -(-int(nodes) // _HEAD_ROWS) * _HEAD_ROWS


def dense_macs(
    channels: Sequence[int], hidden: Sequence[int], box: Sequence[int], head_nodes: int | None = None
) -> dict[str, int]:
    """Multiply-adds of each layer of the dense form on one box of cells.

    The dense form maps ``L`` cells per axis to ``L − 7`` nodes: conv0 and conv1 (2³
    kernels) give ``L−1`` and ``L−2``, the stride-1 max-pool ``L−3`` (no multiply-adds),
    conv2 and conv3 (2³ kernels dilated by 2) ``L−5`` and ``L−7``; linear0..2 then act
    per node. Biases, activations and the pool are not counted (as in
    ``torch.utils.flop_counter``).

    Parameters
    ----------
    channels : (C0, C1, C2, C3), hidden : (H0, H1), the model's widths.
    box : (Lx, Ly, Lz) ints, cells per axis (each ≥ 8).
    head_nodes : int or None, rows the head runs on (with a mask,
        :func:`head_rows` of the masked nodes); None: all ``Π (L − 7)`` nodes.

    Returns
    -------
    macs : dict layer name → multiply-adds (int).
    """
    c = [int(v) for v in channels]
    hh = [int(v) for v in hidden]
    if len(c) != 4 or len(hh) != 2 or min(c + hh) < 1:
        raise ModelError(f"channels must be 4 and hidden 2 positive widths, got {tuple(channels)} and {tuple(hidden)}")
    sizes = [int(v) for v in box]
    if len(sizes) != 3 or min(sizes) < WINDOW:
        raise ModelError(f"box must be 3 cell counts of at least {WINDOW}, got {tuple(box)}")

    def vol(shrink: int) -> int:
        return int(np.prod([v - shrink for v in sizes]))

    n = vol(SHRINK) if head_nodes is None else int(head_nodes)
    k = 8  # 2×2×2 kernel taps
    return {
        "conv0": vol(1) * c[0] * 1 * k,
        "conv1": vol(2) * c[1] * c[0] * k,
        "conv2": vol(5) * c[2] * c[1] * k,
        "conv3": vol(7) * c[3] * c[2] * k,
        "linear0": n * hh[0] * c[3],
        "linear1": n * hh[1] * hh[0],
        "linear2": n * 1 * hh[1],
    }


_INT_VIEW = {torch.float32: torch.int32, torch.bfloat16: torch.int16, torch.float16: torch.int16}


def _relu_(x: torch.Tensor) -> torch.Tensor:
    """In-place ReLU on the integer view (exact, as in :func:`_relu_max_pool_2_stride_1`;
    ~2.7× cheaper than a bfloat16 ``relu_`` on the CPU, measured)."""
    as_int = _INT_VIEW.get(x.dtype)
    if as_int is None:  # pragma: no cover - float64 models
        return F.relu_(x)
    x.view(as_int).clamp_(min=0)
    return x


def _relu_max_pool_2_stride_1(x: torch.Tensor) -> torch.Tensor:
    """``relu(max_pool3d(x, 2, stride=1))``, exactly, on the integer view of ``x``.

    The bit patterns of non-negative IEEE floats sort like the numbers, and every
    negative float's pattern is a negative integer: so ``max(0, max of the 8)`` over
    the integers is the same as over the floats (no NaN in features). Integer maxima
    are plain SIMD ops, ~2× cheaper on the CPU than bfloat16 ones (measured).
    """
    as_int = _INT_VIEW.get(x.dtype)
    if as_int is None:  # pragma: no cover - float64 models
        return F.relu(_max_pool_2_stride_1(x))
    v = _max_pool_2_stride_1(x.view(as_int))
    return v.clamp_(min=0).view(x.dtype)


def save_checkpoint(model: FluidSDFNet, path: str | os.PathLike[str], metadata: Mapping[str, Any] | None = None) -> Path:
    """Write ``model`` with its widths and ``metadata`` (str/number/bool/list values) atomically."""
    path = Path(path)
    meta = dict(metadata or {})
    _check_plain(meta, "metadata")
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "channels": list(model.channels),
        "hidden": list(model.hidden),
        "metadata": meta,
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
    }
    from .io import atomic_output

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as tmp:
        torch.save(payload, tmp)
    return path


def _check_plain(value: Any, where: str) -> None:
    if isinstance(value, Mapping):
        for k, v in value.items():
            if not isinstance(k, str):
                raise ModelError(f"{where} keys must be strings, got {k!r}")
            _check_plain(v, f"{where}[{k!r}]")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
    elif not (value is None or isinstance(value, (str, int, float, bool))):
        raise ModelError(f"{where} must hold only str, numbers, bools, lists and dicts, got {type(value).__name__}")


def load_checkpoint(path: str | os.PathLike[str]) -> tuple[FluidSDFNet, dict[str, Any]]:
    """Read a checkpoint written by :func:`save_checkpoint` → ``(model in eval mode, metadata)``.

    Raises
    ------
    ModelError
        The file is missing, is not a torch file, is not one of ours, or its weights do
        not match its widths.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"model file not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt/pickled-code files
        raise ModelError(f"{path} is not a readable o3d_fluidsurf model file ({type(exc).__name__}: {exc})".split("\n")[0]) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ModelError(f"{path} is not an o3d_fluidsurf model file (no '{FORMAT}' header)")
    if payload.get("version") != FORMAT_VERSION:
        raise ModelError(f"{path} has model format version {payload.get('version')!r}; this library reads {FORMAT_VERSION}")
    try:
        model = FluidSDFNet(payload["channels"], payload["hidden"])
        model.load_state_dict(payload["state_dict"], strict=True)
    except (KeyError, RuntimeError, TypeError) as exc:
        raise ModelError(f"{path}: weights do not match the stored widths ({str(exc).splitlines()[0]})") from None
    model.eval()
    meta = dict(payload.get("metadata") or {})
    meta.setdefault("sha256", hashlib.sha256(path.read_bytes()).hexdigest())
    return model, meta


@functools.lru_cache(maxsize=1)
def _shipped_model(path: str) -> FluidSDFNet:
    return load_checkpoint(path)[0]


def default_model_path() -> Path:
    """Path of the model shipped inside the package."""
    return Path(str(resources.files("o3d_fluidsurf") / "models" / "default.pt"))


def load_model(model: "FluidSDFNet | str | os.PathLike[str] | None" = None) -> FluidSDFNet:
    """Resolve the ``model`` argument of :func:`reconstruct`: a module, a path, or None (shipped)."""
    if isinstance(model, FluidSDFNet):
        return model
    if model is None:
        path = default_model_path()
        if not path.is_file():
            raise ModelError(f"the shipped model is missing ({path}); reinstall o3d_fluidsurf or pass model=")
        # read and hashed once per process; a copy per call, so moving it to a device
        # (reconstruct does) never changes what the next call gets
        return copy.deepcopy(_shipped_model(str(path)))
    if isinstance(model, (str, os.PathLike)):
        return load_checkpoint(model)[0]
    raise ModelError(f"model must be a FluidSDFNet, a path to a model file or None, got {type(model).__name__}")
