"""Stage 6: batched network inference in the dense form over sparse feature tiles."""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator

import numpy as np
import torch

from ._types import Device, Precision
from .errors import InputError, InputTypeError
from .network import SHRINK, FluidSDFNet

__all__ = ["resolve_device", "torch_threads", "run_dense"]


def resolve_device(device: Device | str) -> torch.device:
    """``"auto"`` → CUDA when available, else CPU; ``"cuda"`` without CUDA falls back to CPU with a warning."""
    if device not in ("auto", "cpu", "cuda"):
        raise InputError(f"device must be 'auto', 'cpu' or 'cuda', got {device!r}")
    if device == "cpu":
        return torch.device("cpu")
    if torch.cuda.is_available():
        return torch.device("cuda")
    if device == "cuda":
        warnings.warn("device='cuda' asked for but CUDA is not available: running on the CPU", stacklevel=3)
    return torch.device("cpu")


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
) -> np.ndarray:
    """Evaluate the dense form on a batch of cell blocks.

    Parameters
    ----------
    cells : (T, L, L, L) float32, feature blocks.

    Returns
    -------
    phi : (T, L−7, L−7, L−7) float32, ``φ/Δx`` of the node whose window starts at each cell.
    """
    x = torch.from_numpy(np.ascontiguousarray(cells, dtype=np.float32)).to(device).unsqueeze(1)
    if precision == "bfloat16":
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16):
            y = model.dense(x)
    else:
        y = model.dense(x)
    out = y.squeeze(1).float().cpu().numpy()
    if out.shape[1] != cells.shape[1] - SHRINK:  # pragma: no cover - guards the dense-form contract
        raise RuntimeError("dense form returned an unexpected shape")
    return out
