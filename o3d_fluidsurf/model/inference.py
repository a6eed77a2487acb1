"""Running the network: device and precision, the prepared (compiled-head) model, the dense form on batches of boxes."""

from __future__ import annotations

import contextlib
import copy
import functools
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import torch

from o3d_fluidsurf._types import Device, Precision
from o3d_fluidsurf.errors import InputError, InputTypeError
from o3d_fluidsurf.kernels.runtime import use_compiled
from o3d_fluidsurf.model.head import CompiledHead
from o3d_fluidsurf.model.network import SHRINK, FluidSDFNet
from o3d_fluidsurf.model.one_pass import OnePassSDFNet

#: The networks :func:`prepare_model` converts (the same layers, other widths of conv0 and linear2).
AnyNet = TypeVar("AnyNet", FluidSDFNet, OnePassSDFNet)

__all__ = [
    "resolve_device",
    "resolve_precision",
    "prepare_model",
    "prepare_network",
    "PreparedNetwork",
    "PreparedOnePass",
    "prepare_one_pass",
    "torch_threads",
    "run_dense",
]


def resolve_device(device: Device | str) -> torch.device:
    """``"auto"`` → CUDA when available, else CPU; ``"cuda"`` without CUDA is an InputError
    (a run meant for a GPU should not quietly take hours on the CPU)."""
    if device not in ("auto", "cpu", "cuda"):
        raise InputError(f"device must be 'auto', 'cpu' or 'cuda', got {device!r}")
    if device == "cpu":
        return torch.device("cpu")
    if torch.cuda.is_available():
        return torch.device("cuda")
    if device == "cuda":
        raise InputError(
            "device 'cuda': this torch sees no CUDA device (torch.cuda.is_available() is False); use 'auto' or 'cpu'"
        )
    return torch.device("cpu")


@functools.lru_cache(maxsize=1)
def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bfloat16 products in hardware (AMX tiles or AVX-512-BF16).

    Without them oneDNN emulates bfloat16 and it is slower than float32.
    """
    try:
        return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    except (AttributeError, RuntimeError):  # pragma: no cover - older or exotic torch builds
        return False


#: ``O3D_FLUIDSURF_PRECISION=float32`` (or ``bfloat16``) in the environment decides what
#: ``precision="auto"`` means, on every CPU: the test suite pins float32 with it, so that a
#: machine with bfloat16 units runs the same arithmetic as one without.
PRECISION_ENV = "O3D_FLUIDSURF_PRECISION"


def resolve_precision(precision: Precision | str, device: torch.device) -> Precision:
    """``"auto"`` → ``"bfloat16"`` where the hardware has native bfloat16, else ``"float32"``.

    An explicit ``"float32"`` or ``"bfloat16"`` is kept; ``"auto"`` follows
    :data:`PRECISION_ENV` when it is set.
    """
    if precision not in ("auto", "float32", "bfloat16"):
        raise InputError(f"precision must be 'auto', 'float32' or 'bfloat16', got {precision!r}")
    if precision != "auto":
        return precision  # type: ignore[return-value]
    forced = os.environ.get(PRECISION_ENV, "").strip().lower()
    if forced in ("float32", "bfloat16"):
        return forced  # type: ignore[return-value]
    if forced not in ("", "auto"):
        raise InputError(f"{PRECISION_ENV} must be 'auto', 'float32' or 'bfloat16', got {forced!r}")
    if device.type == "cuda":
        return "bfloat16" if torch.cuda.is_bf16_supported() else "float32"
    return "bfloat16" if cpu_has_native_bf16() else "float32"


def _compiled(device: torch.device) -> bool:
    """Inference's one backend choice: the compiled head on the CPU when the compiled kernels are on."""
    return device.type == "cpu" and use_compiled()


def prepare_model(model: AnyNet, precision: Precision, device: torch.device, *, compiled: bool | None = None) -> AnyNet:
    """The model as inference runs it: on ``device``, in eval mode, in ``precision``.

    bfloat16 gets a converted copy in channels-last layout (oneDNN's fast path for
    small 3-D convolutions; ~1.5–2× over bfloat16 in the default layout, measured
    with ``python -m pipelines.benchmarks.benchmark --network``); the caller's model is left unchanged.
    With ``compiled`` (None: on the CPU when the compiled kernels are on), float32 too
    gets a channels-last copy, the layout of :class:`~o3d_fluidsurf.model.head.CompiledHead`
    (:func:`prepare_network` makes both); elsewhere float32 is the model itself, moved to ``device``.
    """
    device = torch.device(device)
    if compiled is None:
        compiled = _compiled(device)
    bf16 = precision == "bfloat16"
    if not (bf16 or compiled):
        return model.to(device).eval()
    model = copy.deepcopy(model).to(device=device)
    # channels-last trunk: in bfloat16 oneDNN's fast path, in float32 ~1.3× the default
    # layout on an AVX2 CPU (docs/performance.md). bfloat16 converts the convolutions and
    # linear0 (~90 % of the products); the rest of the head stays float32 (cheaper tanh,
    # 0.009 instead of 0.014 Δx max deviation)
    for conv in (model.conv0, model.conv1, model.conv2, model.conv3):
        conv.to(dtype=torch.bfloat16 if bf16 else None, memory_format=torch.channels_last_3d)  # type: ignore[call-overload]
    if bf16:
        model.linear0.to(torch.bfloat16)
    return model.eval()


@dataclass(frozen=True)
class PreparedNetwork:
    """A prepared model (:func:`prepare_model`) and, on the CPU with the compiled kernels,
    its :class:`~o3d_fluidsurf.model.head.CompiledHead` (None: torch only, the reference)."""

    net: FluidSDFNet
    head: CompiledHead | None
    device: torch.device
    precision: Precision

    def dense_values(self, cells: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`FluidSDFNet.dense_values` with this network's head."""
        return self.net.dense_values(cells, mask, head=self.head)

    def dense_values_boxes(
        self, boxes: np.ndarray, k: int, lo: np.ndarray, want: np.ndarray, crop: Sequence[int]
    ) -> np.ndarray:
        """:meth:`FluidSDFNet.dense_values_boxes` with this network's head."""
        return self.net.dense_values_boxes(boxes, k, lo, want, crop, head=self.head)


def prepare_network(model: FluidSDFNet, precision: Precision, device: torch.device) -> PreparedNetwork:
    """:func:`prepare_model` and the compiled head, decided once: the one backend choice of inference."""
    device = torch.device(device)
    compiled = _compiled(device)
    net = prepare_model(model, precision, device, compiled=compiled)
    return PreparedNetwork(net, CompiledHead(net) if compiled else None, device, precision)


@dataclass(frozen=True)
class PreparedOnePass:
    """A prepared one-pass model (:func:`prepare_one_pass`): torch only (the compiled head
    of :class:`PreparedNetwork` has one output; the one-pass head has eight)."""

    net: OnePassSDFNet
    device: torch.device
    precision: Precision

    @torch.inference_mode()
    def values(self, cells: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """:meth:`OnePassSDFNet.dense_values` on numpy boxes.

        cells : (S, inputs, L, L, L) float32 (any strides); mask : (S, L−7, L−7, L−7) bool.
        Returns (mask.sum(), 8) float32 ``φ/Δx`` in ``np.nonzero(mask)`` order.
        """
        nodes = (cells.shape[0],) + tuple(d - SHRINK for d in cells.shape[2:])
        if cells.ndim != 5 or cells.shape[1] != self.net.inputs or mask.shape != nodes:
            raise InputError(
                f"cells must be (S, {self.net.inputs}, L, L, L) and mask (S, L−7, L−7, L−7), got {cells.shape} and {mask.shape}"
            )
        x = torch.from_numpy(np.ascontiguousarray(cells, dtype=np.float32)).to(self.device)
        if self.precision == "bfloat16":
            x = x.to(torch.bfloat16).contiguous(memory_format=torch.channels_last_3d)
        m = torch.from_numpy(np.asarray(mask, dtype=bool)).to(self.device)
        return self.net.dense_values(x, m).cpu().numpy()


def prepare_one_pass(model: OnePassSDFNet, precision: Precision, device: torch.device) -> PreparedOnePass:
    """:func:`prepare_model` for a one-pass network (bfloat16: a converted channels-last copy)."""
    device = torch.device(device)
    precision = resolve_precision(precision, device)
    return PreparedOnePass(prepare_model(model, precision, device, compiled=False), device, precision)


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run torch's CPU kernels on ``threads`` threads inside the block (None: leave as is)."""
    if threads is None:
        yield
        return
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise InputTypeError(f"threads must be a positive integer or None, got {threads!r}")
    before = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)


@torch.inference_mode()
def run_dense(
    model: FluidSDFNet,
    cells: np.ndarray,
    *,
    device: torch.device,
    precision: Precision = "float32",
    mask: np.ndarray | None = None,
    head: CompiledHead | None = None,
) -> np.ndarray:
    """Evaluate the dense form on a batch of cell blocks.

    Parameters
    ----------
    cells : (T, L, L, L) float32, feature blocks (boxes ``(T, Lx, Ly, Lz)`` work alike).
    precision : ``"float32"`` or ``"bfloat16"`` (``"auto"`` is resolved here). A
        float32 ``model`` is converted per call for bfloat16; pass a model from
        :func:`prepare_model` to convert once.
    mask : (T, L−7, L−7, L−7) bool or None, the nodes wanted (the network's head,
        a per-node function, runs on these only).
    head : the model's CompiledHead (:func:`prepare_network`), or None: torch only.

    Returns
    -------
    phi : (T, L−7, L−7, L−7) float32, ``φ/Δx`` of the node whose window starts at each
        cell; with ``mask``, ``(mask.sum(),)`` float32 in ``np.nonzero(mask)`` order.
    """
    precision = resolve_precision(precision, device)
    dtype = torch.bfloat16 if precision == "bfloat16" else torch.float32
    if (
        dtype == torch.bfloat16
        and cells.dtype == np.float32
        and cells.flags.writeable
        and min(cells.strides, default=1) > 0
    ):
        # a view into larger boxes converts to bfloat16 in one pass, without a float32 copy
        x = torch.from_numpy(cells).to(device).unsqueeze(1)
    else:
        x = torch.from_numpy(np.ascontiguousarray(cells, dtype=np.float32)).to(device).unsqueeze(1)
    if model.conv0.weight.dtype != dtype:
        model = prepare_model(model, precision, device, compiled=False)
        head = None  # a head belongs to the model it was made from
    if dtype == torch.bfloat16 or head is not None:
        x = x.to(dtype).contiguous(memory_format=torch.channels_last_3d)
    nodes = (cells.shape[0],) + tuple(d - SHRINK for d in cells.shape[1:])
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != nodes:
            raise InputError(f"mask must have shape {nodes}, got {mask.shape}")
        return model.dense_values(x, torch.from_numpy(mask).to(device), head=head).cpu().numpy()
    out = model.dense_values(x, head=head).cpu().numpy()
    if out.shape != nodes:  # pragma: no cover - guards the dense-form contract
        raise RuntimeError("dense form returned an unexpected shape")
    return out
