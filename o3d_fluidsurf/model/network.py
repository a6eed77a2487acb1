"""The network: FluidSDFNet (paper's 3D CNN) and its dense (shift-and-stitch) form."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from o3d_fluidsurf.errors import ModelError


class Head(Protocol):
    """What the network asks of a compiled head (:class:`o3d_fluidsurf.model.head.CompiledHead`,
    which imports this module: named here by its shape, not imported)."""

    dtype: torch.dtype

    def __call__(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor: ...

    def conv0(
        self, boxes: np.ndarray, k: int, lo: np.ndarray, want: np.ndarray, crop: Sequence[int]
    ) -> tuple[torch.Tensor, torch.Tensor]: ...


FORMAT = "o3d_fluidsurf-sdfnet"


FORMAT_VERSION = 1


WINDOW = 8  # cells per axis in one node's feature window


_HEAD_ROWS = 1024  # granularity of the masked head's row count (see FluidSDFNet.dense_values)


SHRINK = WINDOW - 1  # the dense form maps L cells to L − 7 nodes per axis


class SDFTrunk(nn.Module):
    """The layers and the two training forms both networks share (SPEC §4).

    conv0..conv3 (2³ kernels, ``inputs`` input channels), a 2×2×2 max-pool after conv1,
    then linear0..linear2 with tanh, ``outputs`` values per node. :class:`FluidSDFNet`
    (1 input, 1 output) and :class:`~o3d_fluidsurf.model.one_pass.OnePassSDFNet` (8 or
    16 inputs, 8 fine outputs) differ only in these two widths and in their inference
    forms.

    Parameters
    ----------
    inputs, outputs : input channels of conv0, outputs of linear2.
    channels : (C0, C1, C2, C3), widths of conv0..conv3.
    hidden : (H0, H1), widths of linear0 and linear1.
    """

    def __init__(self, inputs: int, outputs: int, channels: Sequence[int], hidden: Sequence[int]) -> None:
        super().__init__()
        channels = tuple(int(c) for c in channels)
        hidden = tuple(int(h) for h in hidden)
        if len(channels) != 4 or len(hidden) != 2 or min(channels + hidden) < 1:
            raise ModelError(f"channels must be 4 and hidden 2 positive widths, got {channels} and {hidden}")
        self.channels = channels
        self.hidden = hidden
        c0, c1, c2, c3 = channels
        h0, h1 = hidden
        self.conv0 = nn.Conv3d(int(inputs), c0, 2)
        self.conv1 = nn.Conv3d(c0, c1, 2)
        self.conv2 = nn.Conv3d(c1, c2, 2)
        self.conv3 = nn.Conv3d(c2, c3, 2)
        self.linear0 = nn.Linear(c3, h0)
        self.linear1 = nn.Linear(h0, h1)
        self.linear2 = nn.Linear(h1, int(outputs))

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        """Per-node form: ``(B, inputs, 8, 8, 8)`` windows → ``(B, outputs)`` values ``φ/Δx``."""
        x = F.relu(self.conv0(windows))
        x = self.conv1(x)
        x = F.relu(F.max_pool3d(x, 2, 2))
        x = F.relu(self.conv2(x))
        x = F.relu(self.conv3(x))
        return self.mlp(x.flatten(1))

    def dense(self, cells: torch.Tensor) -> torch.Tensor:
        """Dense (shift-and-stitch) form on blocks of cells.

        ``(B, inputs, L, L, L)`` features → ``(B, outputs, L−7, L−7, L−7)``; output ``u`` is
        the node whose window starts at cell ``u`` (node ``u + 4``). Same weights and the
        same arithmetic as :meth:`forward` (up to float summation order), for every node at once.
        """
        x = F.relu(self.conv0(cells))
        x = self.conv1(x)
        x = F.relu(max_pool_2_stride_1(x))
        x = F.relu(F.conv3d(x, self.conv2.weight, self.conv2.bias, dilation=2))
        x = F.relu(F.conv3d(x, self.conv3.weight, self.conv3.bias, dilation=2))
        y = self.mlp(x.movedim(1, -1))  # linear layers act on channels, i.e. 1×1×1 convs
        return y.movedim(-1, 1)

    def mlp(self, x: torch.Tensor) -> torch.Tensor:
        """linear0..linear2 on ``(..., C3)`` trunk channels → ``(..., outputs)``.

        A bfloat16 trunk hands over to a float32 head here (see inference.prepare_model):
        tanh is ~3× cheaper in float32 on the CPU, and the output more accurate.
        """
        x = torch.tanh(self.linear0(x).to(self.linear1.weight.dtype))
        x = torch.tanh(self.linear1(x))
        return self.linear2(x)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


class FluidSDFNet(SDFTrunk):
    """Per-node SDF network: an 8³ feature window → ``φ_n / Δx`` (1 input, 1 output).

    Parameters
    ----------
    channels : (C0, C1, C2, C3), widths of conv0..conv3.
    hidden : (H0, H1), widths of linear0 and linear1.
    """

    def __init__(self, channels: Sequence[int] = (16, 32, 32, 64), hidden: Sequence[int] = (64, 32)) -> None:
        super().__init__(1, 1, channels, hidden)

    def dense_values(
        self, cells: torch.Tensor, mask: torch.Tensor | None = None, *, head: Head | None = None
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
        head : CompiledHead or None. With a head (:func:`o3d_fluidsurf.model.inference.prepare_network`
            makes one on the CPU when the compiled kernels are on) and ``cells`` of the
            trunk's dtype on the CPU, the compiled path runs: the pooling in one pass,
            exact, and the head as two matrix products in the trunk's dtype with compiled
            bias, tanh and output passes; in bfloat16 within its rounding of the torch
            path, in float32 within ~10⁻⁶, tested. Else torch only, the reference.

        Returns
        -------
        (B, L−7, L−7, L−7) float32 ``φ/Δx``, or ``(mask.sum(),)`` in the order of
        ``mask.nonzero()`` when a mask is given.
        """
        compiled = head is not None and cells.dtype == head.dtype and cells.device.type == "cpu"
        x = _relu_(self.conv0(cells))
        if compiled:
            assert head is not None  # for mypy: compiled implies a head
            return self._compiled_after_conv0(x, mask, head)
        x = _relu_max_pool_2_stride_1(self.conv1(x))
        x = _relu_(F.conv3d(x, self.conv2.weight, self.conv2.bias, dilation=2))
        x = F.conv3d(x, self.conv3.weight, self.conv3.bias, dilation=2)
        x = _relu_(x).movedim(1, -1)  # (B, n, n, n, C): channels last for the per-node head
        rows = None
        if mask is not None:
            x = x[mask]
            rows = x.shape[0]
            # Row counts rounded up to a multiple of _HEAD_ROWS: oneDNN caches a matmul
            # primitive per shape, and one per distinct count held much memory; padding
            # rows are computed and dropped.
            padded = head_rows(rows)
            if padded != rows:
                x = torch.cat([x, x.new_zeros(padded - rows, x.shape[1])])
        x = torch.tanh_(self.linear0(x).to(self.linear1.weight.dtype))
        x = torch.tanh_(self.linear1(x))
        out = self.linear2(x)[..., 0].float()
        return out if rows is None else out[:rows]

    def _compiled_after_conv0(self, x: torch.Tensor, mask: torch.Tensor | None, head: Head) -> torch.Tensor:
        x = _relu_max_pool_compiled(self.conv1(x))
        x = _relu_(F.conv3d(x, self.conv2.weight, self.conv2.bias, dilation=2))
        x = F.conv3d(x, self.conv3.weight, self.conv3.bias, dilation=2)
        return head(x, mask)  # it applies conv3's ReLU

    def dense_values_boxes(
        self,
        boxes: np.ndarray,
        k: int,
        lo: np.ndarray,
        want: np.ndarray,
        crop: Sequence[int],
        *,
        head: Head | None,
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
        head : the CompiledHead of this (prepared) model.

        Returns
        -------
        (want.sum(),) float32 ``φ/Δx`` in the order of ``want.nonzero()``.
        """
        if head is None:
            raise ModelError(
                "dense_values_boxes needs the compiled head of prepare_network(model, precision, cpu) with numba installed"
            )
        with torch.inference_mode():
            x, mask = head.conv0(boxes, k, lo, want, crop)
            return self._compiled_after_conv0(x, mask, head).numpy()


def max_pool_2_stride_1(x: torch.Tensor) -> torch.Tensor:
    """``max_pool3d(x, 2, stride=1)`` as three pairwise maxima (exact; ~3× faster on CPU)."""
    x = torch.maximum(x[:, :, :-1], x[:, :, 1:])
    x = torch.maximum(x[:, :, :, :-1], x[:, :, :, 1:])
    return torch.maximum(x[..., :-1], x[..., 1:])


def _relu_max_pool_compiled(x: torch.Tensor) -> torch.Tensor:
    """:func:`_relu_max_pool_2_stride_1` in one compiled pass over a channels-last tensor (exact)."""
    import o3d_fluidsurf.kernels.network as _network

    as_int = INT_VIEW[x.dtype]
    cl = x.permute(0, 2, 3, 4, 1).contiguous()  # no copy when x is channels-last
    b, X, Y, Z, c = cl.shape
    out = torch.empty((b, X - 1, Y - 1, Z - 1, c), dtype=as_int)
    _network.relu_max_pool(cl.view(as_int).numpy(), out.numpy())
    return out.view(x.dtype).permute(0, 4, 1, 2, 3)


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


INT_VIEW = {torch.float32: torch.int32, torch.bfloat16: torch.int16, torch.float16: torch.int16}


def _relu_(x: torch.Tensor) -> torch.Tensor:
    """In-place ReLU on the integer view (exact, as in :func:`_relu_max_pool_2_stride_1`;
    ~2.7× cheaper than a bfloat16 ``relu_`` on the CPU, measured)."""
    as_int = INT_VIEW.get(x.dtype)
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
    as_int = INT_VIEW.get(x.dtype)
    if as_int is None:  # pragma: no cover - float64 models
        return F.relu(max_pool_2_stride_1(x))
    v = max_pool_2_stride_1(x.view(as_int))
    return v.clamp_(min=0).view(x.dtype)
