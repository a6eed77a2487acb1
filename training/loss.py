"""The loss of docs/method.md §8: squared error plus the polynomial-fit regulariser ``λ ΦᵀKΦ``."""

from __future__ import annotations

import itertools

import numpy as np
import torch

__all__ = ["OFFSETS", "FINE_OFFSETS", "vandermonde", "projection_K", "fine_K", "SDFLoss", "OnePassLoss"]

#: The 27 node offsets of a training block, in the order of the dense form's flattened
#: (3, 3, 3) output indexed [x, y, z]: index 9·(x+1) + 3·(y+1) + (z+1).
OFFSETS = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.float64)

#: The 216 fine positions of a one-pass training block (issue #24), in cell units around
#: the centre node: the 8 fine nodes ``n + (a, b, c)/2`` of each of the 27 nodes, as the
#: 6³ fine lattice flattened ``[x, y, z]`` (index 36·f₁ + 6·f₂ + f₃, position ``−1 + f/2``),
#: the order of :func:`o3d_fluidsurf.model.one_pass.interleave` of the dense form's output.
FINE_OFFSETS = np.array(list(itertools.product(np.arange(6) / 2.0 - 1.0, repeat=3)), dtype=np.float64)


def vandermonde(offsets: np.ndarray = OFFSETS) -> np.ndarray:
    """``A``: (27, 10) float64 with columns x², xy, xz, y², yz, z², x, y, z, 1."""
    x, y, z = offsets.T
    return np.stack([x * x, x * y, x * z, y * y, y * z, z * z, x, y, z, np.ones_like(x)], axis=1)


def projection_K(offsets: np.ndarray = OFFSETS) -> np.ndarray:
    """``K = I − A (AᵀA)⁻¹ Aᵀ``: (27, 27) float64, the residual of a least-squares quadratic fit."""
    A = vandermonde(offsets)
    return np.eye(A.shape[0]) - A @ np.linalg.solve(A.T @ A, A.T)


def fine_K(mode: str = "fine") -> np.ndarray:
    """The regulariser of a one-pass block's 216 fine outputs (:data:`FINE_OFFSETS` order).

    ``"fine"``: :func:`projection_K` of the 6³ fine lattice (216×216, rank 206): the
    residual of one quadratic fit through all eight staggers' values. ``"stagger"``: the
    27-point ``K`` on each stagger's own 3³ nodes (block diagonal after a permutation,
    rank 8·17 = 136): the v1 regulariser once per stagger; it does not couple the
    staggers, so a per-stagger offset (an odd–even pattern on the fine lattice) costs
    nothing. The model card ("One-pass members") says which is used and why.
    """
    if mode == "fine":
        return projection_K(FINE_OFFSETS)
    if mode == "stagger":
        k27 = projection_K()
        out = np.zeros((216, 216))
        f = np.arange(6)
        for a, b, c in itertools.product((0, 1), repeat=3):
            idx = (36 * f[a::2][:, None, None] + 6 * f[b::2][None, :, None] + f[c::2][None, None, :]).reshape(-1)
            out[np.ix_(idx, idx)] = k27
        return out
    raise ValueError(f"unknown K mode {mode!r} (fine, stagger)")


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


class OnePassLoss(SDFLoss):
    """:class:`SDFLoss` over a one-pass block's 216 fine outputs, with ``K`` of :func:`fine_K`.

    Parameters
    ----------
    lam : float, weight λ of the regulariser; mode : ``"fine"`` or ``"stagger"`` (:func:`fine_K`).
    """

    def __init__(self, lam: float = 1.0, mode: str = "fine") -> None:
        super().__init__(lam)
        self.mode = mode
        self.K = torch.from_numpy(fine_K(mode)).float()
