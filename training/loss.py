"""The loss of docs/method.md §8: squared error plus the polynomial-fit regulariser ``λ ΦᵀKΦ``."""

from __future__ import annotations

import itertools

import numpy as np
import torch

__all__ = ["OFFSETS", "vandermonde", "projection_K", "SDFLoss"]

#: The 27 node offsets of a training block, in the order of the dense form's flattened
#: (3, 3, 3) output indexed [x, y, z]: index 9·(x+1) + 3·(y+1) + (z+1).
OFFSETS = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.float64)


def vandermonde(offsets: np.ndarray = OFFSETS) -> np.ndarray:
    """``A``: (27, 10) float64 with columns x², xy, xz, y², yz, z², x, y, z, 1."""
    x, y, z = offsets.T
    return np.stack([x * x, x * y, x * z, y * y, y * z, z * z, x, y, z, np.ones_like(x)], axis=1)


def projection_K(offsets: np.ndarray = OFFSETS) -> np.ndarray:
    """``K = I − A (AᵀA)⁻¹ Aᵀ``: (27, 27) float64, the residual of a least-squares quadratic fit."""
    A = vandermonde(offsets)
    return np.eye(A.shape[0]) - A @ np.linalg.solve(A.T @ A, A.T)


class SDFLoss(torch.nn.Module):
    """``L = ‖Φ − Φᵗ‖² + λ ΦᵀKΦ`` per sample, averaged over the batch.

    Parameters
    ----------
    lam : float, weight λ of the regulariser (1 in the paper).
    """

    def __init__(self, lam: float = 1.0) -> None:
        super().__init__()
        self.lam = float(lam)
        self.register_buffer("K", torch.from_numpy(projection_K()).float())

    def terms(self, phi: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Batch means of the data term and of ``ΦᵀKΦ`` (unweighted).

        phi, target : (B, 27) float32, in units of Δx.
        """
        data = ((phi - target) ** 2).sum(dim=1).mean()
        reg = ((phi @ self.K) * phi).sum(dim=1).mean()
        return data, reg

    def forward(self, phi: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        data, reg = self.terms(phi, target)
        return data + self.lam * reg
