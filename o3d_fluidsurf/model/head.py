"""The compiled CPU head: ReLU, pooling and the MLP head on compiled kernels, for the dense form."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from o3d_fluidsurf.errors import InputError, ModelError
from o3d_fluidsurf.model.network import INT_VIEW, SHRINK, FluidSDFNet, head_rows


class CompiledHead:
    """The head of a bfloat16 or float32 model, for :meth:`FluidSDFNet.dense_values` with ``compiled``.

    torch runs the head as seven passes over the nodes (the masked row gather, linear0,
    the conversion to float32, tanh, linear1, tanh, linear2), and the small float32
    products are slow on the CPU. Here: conv3's ReLU and the gather of the rows of the
    nodes asked for are one compiled pass (instead of torch's ReLU, an index list and
    index_select); linear0 and linear1 are plain bfloat16
    products (AMX); their bias and tanh (a rational approximation, |error| < 4·10⁻⁷)
    are one compiled pass each, the second one ending in linear2's dot product in
    float32.
    Against the torch path this also rounds linear1's weights and inputs to bfloat16.

    A float32 model (the path of CPUs without bfloat16 units) gets the same passes in
    float32, where torch's tanh is the head's largest cost (``docs/performance.md``,
    "Measurements behind the code", "Compiled head"). It differs from the
    torch path only by the rational tanh and the order of sums.

    Built by :func:`o3d_fluidsurf.model.inference.prepare_model` from the model's weights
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
            self.b_conv0 = model.conv0.bias.detach().to(dt).float().numpy().copy()  # type: ignore[union-attr]

    def conv0(
        self, boxes: np.ndarray, k: int, lo: np.ndarray, want: np.ndarray, crop: Sequence[int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``relu(conv0)`` of the crops (see :meth:`FluidSDFNet.dense_values_boxes`) →
        ((S, C0, cx + 6, cy + 6, cz + 6) channels-last in the trunk's dtype, (S, cx, cy, cz) bool mask)."""
        import o3d_fluidsurf.kernels.network as _network

        cx, cy, cz = (int(v) for v in crop)
        s, c0 = boxes.shape[0], self.w_conv0.shape[1]
        lo = np.asarray(lo, np.int64).reshape(-1, 3)
        # the compiled pass has no bounds checks: every crop must lie in its box and in want
        if boxes.ndim != 4 or want.ndim != 4 or lo.shape[0] != s or want.shape[0] != s or min(cx, cy, cz) < 1:
            raise InputError(
                f"boxes (S, E, E, E), want (S, e, e, e) and lo (S, 3) must agree, got {boxes.shape}, {want.shape}, {lo.shape}"
            )
        need = np.asarray([cx, cy, cz]) + lo
        if s and (
            lo.min() < 0
            or (need > np.asarray(want.shape[1:])).any()
            or (k + need + SHRINK > np.asarray(boxes.shape[1:])).any()
        ):
            raise InputError(
                f"crops {crop} at offsets lo (k = {k}) pass the boxes {boxes.shape[1:]} or want {want.shape[1:]}"
            )
        out = torch.empty((s, cx + SHRINK - 1, cy + SHRINK - 1, cz + SHRINK - 1, c0), dtype=self.dtype)
        mask = np.empty((s, cx, cy, cz), np.bool_)
        if self.dtype == torch.bfloat16:
            kernel, dst = _network.conv0_relu_bf16, out.view(torch.int16).numpy()
        else:
            kernel, dst = _network.conv0_relu_f32, out.numpy()
        kernel(
            np.ascontiguousarray(boxes, np.float32),
            int(k),
            np.ascontiguousarray(lo),
            np.ascontiguousarray(want, np.bool_),
            self.w_conv0,
            self.b_conv0,
            dst,
            mask,
        )
        return out.permute(0, 4, 1, 2, 3), torch.from_numpy(mask)

    def __call__(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """conv3's output before its ReLU, ``(B, C3, n, n, n)`` in the trunk's dtype → φ/Δx (float32)."""
        import o3d_fluidsurf.kernels.network as _network

        b, c3 = x.shape[0], x.shape[1]
        nodes = x.shape[2:]
        flat = x.permute(0, 2, 3, 4, 1).reshape(-1, c3)  # a view when x is channels-last
        if mask is None:
            pick = np.zeros(0, np.bool_)
            n = flat.shape[0]
        else:
            if tuple(mask.shape) != (b,) + tuple(nodes):
                # the compiled pass reads one flag per node: anything else would read past it
                raise InputError(
                    f"mask must have shape {(b,) + tuple(nodes)} (one flag per node), got {tuple(mask.shape)}"
                )
            pick = np.ascontiguousarray(mask.reshape(-1).cpu().numpy(), np.bool_)
            n = int(np.count_nonzero(pick))
        # conv3's ReLU and the selection of the rows in one pass, into rows rounded up
        # to one matmul shape per 1024 (see dense_values); the padding rows are zero
        as_int = INT_VIEW[self.dtype]
        g = torch.empty((head_rows(n), c3), dtype=self.dtype)
        _network.relu_rows(flat.view(as_int).numpy(), pick, g.view(as_int).numpy())
        h = torch.mm(g, self.w0t)
        out = np.empty(g.shape[0], np.float32)
        t = torch.empty_like(h)  # not in place: aliased, the float32 pass ran 3× slower (measured)
        if self.dtype == torch.bfloat16:
            _network.bias_tanh_bf16(h.view(torch.int16).numpy(), self.b0, t.view(torch.int16).numpy())
            h1 = torch.mm(t, self.w1t)
            _network.bias_tanh_dot_bf16(h1.view(torch.int16).numpy(), self.b1, self.w2, self.b2, out)
        else:
            _network.bias_tanh_f32(h.numpy(), self.b0, t.numpy())
            h1 = torch.mm(t, self.w1t)
            _network.bias_tanh_dot_f32(h1.numpy(), self.b1, self.w2, self.b2, out)
        phi = torch.from_numpy(out[:n])
        return phi if mask is not None else phi.reshape((b,) + tuple(nodes))
