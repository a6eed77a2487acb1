"""Particle attributes onto any points (mesh vertices, voxels): SPH averages."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from o3d_fluidsurf.errors import InputError, InputTypeError
from o3d_fluidsurf.structures.level_set import LevelSet
from o3d_fluidsurf.structures.particles import as_positions, resolve_attribute

if TYPE_CHECKING:  # pragma: no cover
    from o3d_fluidsurf.structures.particles import ParticleData

#: Points handled per batch of the KD-tree search: bounds the pair arrays (≈ 24 bytes
#: per particle–point pair, ~100–250 pairs per point at the default radius).
_BATCH_POINTS = 8192


def cubic_spline(r: np.ndarray, radius: float) -> np.ndarray:
    """splashsurf's cubic spline kernel ``W(r)`` with compact support ``radius`` (3-D normalised).

    With ``q = r / radius``: ``8/(π R³) · (1 − 6q² + 6q³)`` for ``q ≤ ½``,
    ``8/(π R³) · 2(1 − q)³`` for ``½ < q ≤ 1``, else 0.

    Parameters
    ----------
    r : (...) float, distances ≥ 0 (world units).
    radius : float, compact support radius R (world units).

    Returns
    -------
    W : (...) float64, in 1/length³.
    """
    q = np.asarray(r, dtype=np.float64) / radius
    c = 8.0 / (math.pi * radius**3)
    inner = 1.0 - 6.0 * q * q + 6.0 * q * q * q
    outer = 2.0 * np.clip(1.0 - q, 0.0, None) ** 3
    return c * np.where(q <= 0.5, inner, outer)


def default_radius(surface: "LevelSet") -> float:
    """The default interpolation radius for a reconstruction: the feature kernel radius.

    ``3 Δx`` with ``Δx = surface.stats["feature_voxel_size"]`` when the reconstruction
    (or the VDB it was read from) recorded it, else ``6 h`` (``h = Δx / 2`` is the
    output spacing). World length units.
    """
    stats = surface.stats if isinstance(surface.stats, dict) else {}
    fvs = stats.get("feature_voxel_size")
    if isinstance(fvs, (int, float)) and not isinstance(fvs, bool) and math.isfinite(fvs) and fvs > 0:
        return 3.0 * float(fvs)
    return 6.0 * float(surface.voxel_size)


def _check_radius(radius: Any) -> float:
    if isinstance(radius, bool) or not isinstance(radius, (int, float, np.floating, np.integer)):
        raise InputTypeError(f"radius must be a positive number, got {type(radius).__name__}")
    r = float(radius)
    if not math.isfinite(r) or r <= 0:
        raise InputError(f"radius must be a positive finite length, got {radius!r}")
    return r


def _check_values(values: Any, n: int, name: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim not in (1, 2) or arr.shape[0] != n:
        raise InputError(f"{name} must have shape ({n},) or ({n}, k) (one row per particle), got {arr.shape}")
    if arr.dtype.kind not in "fiubUS":
        raise InputTypeError(f"{name} must hold numbers, booleans or strings, got dtype {arr.dtype}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr.reshape(n, -1)).all(axis=1))[0])
        raise InputError(f"{name} holds non-finite values (NaN or inf), the first at particle {bad}")
    return arr


class _Weights:
    """The kernel weights between M points and N particles, as sparse pairs in chunks.

    Each chunk covers the points ``start … start + len - 1`` and holds, per pair,
    ``point`` (local index in the chunk), ``particle`` and ``weight`` ``V_j · W(|x_i − x_j|)``
    (0 for pairs exactly at ``r = R``, which change no sum). Kept in chunks, never
    concatenated, so the pair arrays of one chunk bound the memory.

    Attributes
    ----------
    nearest : (M,) int64, the nearest particle of each point.
    total : (M,) float64, the sum of the weights of each point (0: no particle in reach).
    """

    def __init__(self, nearest: np.ndarray) -> None:
        self.nearest = nearest
        self.total = np.zeros(nearest.shape[0], dtype=np.float64)
        self._chunks: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def add(self, start: int, count: int, point: np.ndarray, particle: np.ndarray, weight: np.ndarray) -> None:
        """Pairs of points ``start … start + count - 1``; ``point`` is local to the chunk."""
        self.total[start : start + count] = np.bincount(point, weights=weight, minlength=count)
        ref = self.nearest[start : start + count][point]  # the reference particle of each pair's point
        self._chunks.append((start, count, point, particle, weight, ref))

    def apply(self, values: np.ndarray) -> np.ndarray:
        """Interpolate ``values`` (N,) or (N, k) → (M,) or (M, k); see the module docstring."""
        if values.dtype.kind != "f":
            return values[self.nearest].copy()
        v = values.astype(np.float64).reshape(values.shape[0], -1)
        m = self.nearest.shape[0]
        scale = np.divide(1.0, self.total, out=np.zeros(m), where=self.total > 0)
        out = np.empty((m, v.shape[1]), dtype=np.float64)
        for c in range(v.shape[1]):
            col = np.ascontiguousarray(v[:, c])  # 1-D gathers are several times faster than row gathers
            out[:, c] = col[self.nearest]
            for start, count, point, particle, weight, ref in self._chunks:
                diff = col[particle]
                diff -= col[ref]
                diff *= weight
                sl = slice(start, start + count)
                out[sl, c] += np.bincount(point, weights=diff, minlength=count) * scale[sl]
        return out[:, 0] if values.ndim == 1 else out


def _weights_kdtree(positions: np.ndarray, points: np.ndarray, radius: float, volumes: np.ndarray | None) -> _Weights:
    from scipy.spatial import cKDTree

    tree = cKDTree(positions)
    m = points.shape[0]
    _, nearest = tree.query(points, k=1) if m else (None, np.zeros(0, np.int64))
    out = _Weights(np.asarray(nearest, dtype=np.int64))
    for s in range(0, m, _BATCH_POINTS):
        chunk = points[s : s + _BATCH_POINTS]
        pairs = cKDTree(chunk).sparse_distance_matrix(tree, radius, output_type="ndarray")
        j = pairs["j"].astype(np.int64)
        w = cubic_spline(pairs["v"], radius)
        if volumes is not None:
            w *= volumes[j]
        out.add(s, chunk.shape[0], pairs["i"].astype(np.int64), j, w)
    return out


def _weights_brute(positions: np.ndarray, points: np.ndarray, radius: float, volumes: np.ndarray | None) -> _Weights:
    """Every point against every particle (the slow, obviously-correct reference)."""
    m = points.shape[0]
    rows = max(1, 2_000_000 // max(positions.shape[0], 1))
    chunks = []
    nearest = np.empty(m, dtype=np.int64)
    for s in range(0, m, rows):
        d = np.linalg.norm(points[s : s + rows, None, :] - positions[None, :, :], axis=2)
        nearest[s : s + rows] = d.argmin(axis=1)
        i, j = np.nonzero(d <= radius)
        w = cubic_spline(d[i, j], radius)
        if volumes is not None:
            w = w * volumes[j]
        chunks.append((s, d.shape[0], i.astype(np.int64), j.astype(np.int64), w))
    out = _Weights(nearest)
    for chunk in chunks:
        out.add(*chunk)
    return out


def _volumes(densities: Any, n: int) -> np.ndarray | None:
    if densities is None:
        return None
    rho = np.asarray(densities, dtype=np.float64)
    if rho.ndim == 2 and rho.shape[1] == 1:
        rho = rho[:, 0]
    if rho.shape != (n,):
        raise InputError(f"densities must have shape ({n},), got {rho.shape}")
    if not (np.isfinite(rho).all() and (rho > 0).all()):
        raise InputError("densities must be positive and finite")
    return 1.0 / rho


def _weights(positions: Any, points: Any, radius: Any, densities: Any, method: str) -> tuple[_Weights, int]:
    pos = as_positions(positions, name="positions")
    if isinstance(points, np.ndarray) and points.shape == (0, 3):
        pts = np.zeros((0, 3), dtype=np.float64)  # as_positions refuses empty sets; no points is fine here
    else:
        pts = as_positions(points, name="points")
    r = _check_radius(radius)
    vol = _volumes(densities, pos.shape[0])
    if method == "kdtree":
        return _weights_kdtree(pos, pts, r, vol), pos.shape[0]
    if method == "brute":
        return _weights_brute(pos, pts, r, vol), pos.shape[0]
    raise InputError(f"method must be 'kdtree' or 'brute', got {method!r}")


def interpolate(
    positions: Any,
    values: Any,
    points: Any,
    radius: float,
    *,
    densities: Any = None,
    method: str = "kdtree",
) -> np.ndarray:
    """Interpolate one per-particle attribute onto points (see the module docstring).

    Parameters
    ----------
    positions : (N, 3) array_like or open3d point cloud, particle positions (world units).
    values : (N,) or (N, k) array, the attribute per particle. Floats are averaged;
        integers, booleans and strings take the nearest particle's value.
    points : (M, 3) array_like or open3d point cloud, where to evaluate (M may be 0).
    radius : float, compact support radius R of the kernel (world length units).
    densities : (N,) array or None; given, the weights are ``W/ρ_j`` (Shepard SPH),
        else plain ``W``.
    method : ``"kdtree"`` (scipy cKDTree, the default) or ``"brute"`` (every pair; the
        reference the tests compare against).

    Returns
    -------
    (M,) or (M, k): float64 for floating-point ``values``, else ``values``' dtype.
    """
    w, n = _weights(positions, points, radius, densities, method)
    return w.apply(_check_values(values, n, "values"))


def interpolate_attributes(
    particles: "ParticleData",
    names: Sequence[str],
    points: Any,
    radius: float,
    *,
    densities: Any = None,
    method: str = "kdtree",
) -> dict[str, np.ndarray]:
    """Interpolate several attributes of ``particles`` onto ``points`` (one neighbour search).

    Parameters
    ----------
    particles : ParticleData.
    names : attribute names or aliases (:func:`resolve_attribute`).
    points, radius, densities, method : as in :func:`interpolate`.

    Returns
    -------
    dict, the attribute name *as stored in ``particles``* → ``(M,)`` or ``(M, k)`` values.

    Raises
    ------
    InputError
        A name matches no attribute (the message lists the available ones).
    """
    from o3d_fluidsurf.structures.particles import ParticleData

    if not isinstance(particles, ParticleData):
        raise InputTypeError(f"particles must be a ParticleData, got {type(particles).__name__}")
    if isinstance(names, str):
        raise InputTypeError(f"names must be a sequence of str, not a str ({names!r}); use [{names!r}]")
    where = str(particles.source) if particles.source is not None else "the particle data"
    resolved = list(dict.fromkeys(resolve_attribute(nm, particles.attributes, where=where) for nm in names))
    w, n = _weights(particles.positions, points, radius, densities, method)
    return {k: w.apply(_check_values(particles.attributes[k], n, f"attribute {k!r}")) for k in resolved}
