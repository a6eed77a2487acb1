"""Stage 1: particle input — conversion, validation and the voxel-size suggestion."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .blocks import column_min
from .errors import InputError, InputTypeError

__all__ = ["as_positions", "check_voxel_size", "suggest_voxel_size", "grid_origin"]


def as_positions(points: Any, *, name: str = "points") -> np.ndarray:
    """Convert particles to a validated ``(N, 3) float64`` array.

    Parameters
    ----------
    points : open3d.geometry.PointCloud, open3d.t.geometry.PointCloud or array_like (N, 3)
        Particle positions (they sample the fluid volume).

    Returns
    -------
    positions : (N, 3) float64, C-contiguous, a copy owned by the caller.
    """
    arr = _to_array(points, name)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise InputTypeError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name} must have shape (N, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise InputError(f"{name} is empty: at least one particle is needed")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise InputError(
            f"{name} holds {int((~finite).sum())} non-finite position(s) (NaN or inf), the first at index {bad}"
        )
    return arr.copy() if arr is points else arr


def _to_array(points: Any, name: str) -> np.ndarray:
    try:
        import open3d as o3d
    except ImportError:  # pragma: no cover - open3d is a hard dependency
        o3d = None
    if o3d is not None:
        if isinstance(points, o3d.geometry.PointCloud):
            return np.asarray(points.points)
        if isinstance(points, o3d.t.geometry.PointCloud):
            if "positions" not in points.point:
                raise InputError(f"{name} (open3d.t PointCloud) has no 'positions' attribute")
            return points.point.positions.cpu().numpy()
    if isinstance(points, (str, bytes)) or points is None:
        raise InputTypeError(
            f"{name} must be an open3d PointCloud or an (N, 3) array, got {type(points).__name__}"
        )
    if hasattr(points, "detach") and hasattr(points, "cpu"):  # torch tensor
        points = points.detach().cpu().numpy()
    try:
        return np.asarray(points)
    except (ValueError, TypeError) as exc:
        raise InputTypeError(f"{name} cannot be converted to an (N, 3) array: {exc}") from None


def check_voxel_size(voxel_size: Any, *, name: str = "voxel_size") -> float:
    """Return ``voxel_size`` as a float or raise if it is not a positive finite number."""
    if isinstance(voxel_size, bool) or not isinstance(voxel_size, (int, float, np.integer, np.floating)):
        raise InputTypeError(f"{name} must be a positive finite number, got {type(voxel_size).__name__}")
    value = float(voxel_size)
    if not math.isfinite(value) or value <= 0.0:
        raise InputError(f"{name} must be a positive finite number, got {voxel_size!r}")
    return value


def grid_origin(positions: np.ndarray, voxel_size: float) -> np.ndarray:
    """World-aligned origin: a whole multiple of ``voxel_size`` at or below the data.

    Positions are taken relative to it before any float32 arithmetic, so data far from
    the world origin keeps its precision, and translating the particles by whole cells
    shifts the origin by exactly those cells.

    Returns
    -------
    origin_cells : (3,) int64, the origin in units of ``voxel_size``.
    """
    return np.floor(column_min(positions) / voxel_size).astype(np.int64)


def suggest_voxel_size(points: Any, ppc: float = 2.0, *, sample: int = 20000, seed: int = 0) -> float:
    """Suggest a feature cell size ``Δx`` giving about ``ppc`` particles per cell.

    The particle number density is estimated from the distance to the 32nd nearest
    neighbour, ``n ≈ 31.5 / (4/3 π r³)`` (median over up to ``sample`` particles, which
    is robust both to the free surface and to lattice-like SPH sampling), and
    ``Δx = (ppc / n)^(1/3)``.

    Parameters
    ----------
    points : open3d PointCloud or array_like (N, 3)
    ppc : float, particles per cell wanted (> 0)

    Returns
    -------
    voxel_size : float, absolute length.
    """
    positions = as_positions(points)
    ppc = check_voxel_size(ppc, name="ppc")
    n = positions.shape[0]
    if n < 2:
        raise InputError("suggest_voxel_size needs at least 2 particles; pass voxel_size explicitly")
    from scipy.spatial import cKDTree

    k = min(32, n - 1)
    rng = np.random.default_rng(seed)
    queries = positions if n <= sample else positions[rng.choice(n, sample, replace=False)]
    dist, _ = cKDTree(positions).query(queries, k=k + 1)
    r = float(np.median(dist[:, k]))
    if r <= 0.0:
        raise InputError("particles coincide: cannot estimate a spacing; pass voxel_size explicitly")
    density = (k - 0.5) / (4.0 / 3.0 * math.pi * r**3)
    return float((ppc / density) ** (1.0 / 3.0))
