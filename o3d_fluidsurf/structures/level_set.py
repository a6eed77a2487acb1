"""A narrow-band signed distance field on a sparse block grid: the data every output stage takes."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from o3d_fluidsurf.errors import InputError
from o3d_fluidsurf.structures.blocks import BLOCK, BlockGrid
from o3d_fluidsurf.structures.particles import as_positions, check_voxel_size

if TYPE_CHECKING:  # pragma: no cover
    from typing_extensions import Self

__all__ = ["LevelSet", "DENSE_LIMIT"]

#: ``to_dense`` refuses grids larger than this many points unless told otherwise.
DENSE_LIMIT = 256**3


@dataclass
class LevelSet:
    """A narrow-band SDF φ (negative inside), sampled on a uniform grid of spacing ``h``.

    Grid point (node) ``N`` — an integer triple, the same as OpenVDB voxel ``ijk`` —
    sits at world position ``N · h``. Values are stored in sparse 8³ blocks; every
    node outside the stored blocks has the value ``+band``.

    Attributes
    ----------
    grid : BlockGrid of float32, values of φ in world length units at nodes
        ``local + origin_index`` (local block indices keep small numbers far from the
        world origin).
    voxel_size : float, the output spacing ``h`` (Δx/2 after resolution doubling).
    origin_index : (3,) int64, global node index of local node 0.
    band : float, half-width of the band in world units (φ is clamped to ±band).
    stats : dict, what the reconstruction measured (timings, counts, parameters).
    """

    grid: BlockGrid
    voxel_size: float
    origin_index: np.ndarray
    band: float
    stats: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.voxel_size = check_voxel_size(self.voxel_size)
        self.origin_index = np.asarray(self.origin_index, dtype=np.int64).reshape(3)

    # ------------------------------------------------------------------ queries
    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space ``(lower (3,), upper (3,))`` of the nodes whose value is below ``+band``.

        An empty surface (no fluid) has ``lower == upper == origin``.
        """
        inside = self.grid.data < self.band
        if not inside.any():
            o = self.origin_index * self.voxel_size
            return o.astype(np.float64), o.astype(np.float64)
        coords = self.grid.coords
        k, i, j, l = np.nonzero(inside)
        nodes = coords[k] * self.grid.block + np.stack([i, j, l], axis=1)
        lo = (nodes.min(axis=0) + self.origin_index) * self.voxel_size
        hi = (nodes.max(axis=0) + self.origin_index) * self.voxel_size
        return lo.astype(np.float64), hi.astype(np.float64)

    def sample(self, points: Any) -> np.ndarray:
        """Trilinear φ at world positions.

        Parameters
        ----------
        points : (M, 3) array_like or open3d point cloud, world positions.

        Returns
        -------
        phi : (M,) float64; ``+band`` far outside, ``-band`` deep inside.
        """
        p = as_positions(points, name="points")
        g = p / self.voxel_size - self.origin_index  # local node coordinates
        base = np.floor(g).astype(np.int64)
        t = g - base
        out = np.zeros(p.shape[0], dtype=np.float64)
        for corner in np.ndindex(2, 2, 2):
            c = np.asarray(corner)
            w = np.prod(np.where(c == 1, t, 1.0 - t), axis=1)
            out += w * self.grid.values_at(base + c).astype(np.float64)
        return out

    def gradient(self, points: Any, *, method: str = "central") -> np.ndarray:
        """∇φ at world positions, from the grid values.

        Two estimates (``method``):

        * ``"central"`` (default): the central-difference gradient at each of the
          eight nodes of the point's cell, ``(φ[N + e] − φ[N − e]) / 2h``, trilinearly
          interpolated like :meth:`sample`. Continuous across cells and second-order
          accurate: on a sphere of radius 10 h its direction is within ~0.1° of the
          true normal (``tests/test_mesh_options.py`` measures it).
        * ``"trilinear"``: the exact gradient of the trilinear interpolant of
          :meth:`sample` (within a cell ``∂φ/∂x`` is the bilinear interpolation in y, z
          of the cell's x-differences). Only first-order: it is constant along x
          within a cell, ~3° off on a sphere of radius 10 h, ~0.8° at 40 h.

        Parameters
        ----------
        points : (M, 3) array_like, world positions.
        method : "central" or "trilinear".

        Returns
        -------
        grad : (M, 3) float64, world units per world unit (≈ unit length near the
            surface of a distance field; 0 where φ is clamped to ±band).
        """
        if method not in ("central", "trilinear"):
            raise InputError(f"method must be 'central' or 'trilinear', got {method!r}")
        p = as_positions(points, name="points")
        g = p / self.voxel_size - self.origin_index
        base = np.floor(g).astype(np.int64)
        t = g - base
        grad = np.zeros((p.shape[0], 3), dtype=np.float64)
        eye = np.eye(3, dtype=np.int64)
        for corner in np.ndindex(2, 2, 2):
            c = np.asarray(corner)
            w = np.where(c == 1, t, 1.0 - t)  # (M, 3) per-axis weights
            node = base + c
            if method == "central":
                weight = np.prod(w, axis=1)
                for a in range(3):
                    up = self.grid.values_at(node + eye[a]).astype(np.float64)
                    down = self.grid.values_at(node - eye[a]).astype(np.float64)
                    grad[:, a] += weight * 0.5 * (up - down)
            else:
                v = self.grid.values_at(node).astype(np.float64)
                sign = np.where(c == 1, 1.0, -1.0)
                grad[:, 0] += sign[0] * w[:, 1] * w[:, 2] * v
                grad[:, 1] += sign[1] * w[:, 0] * w[:, 2] * v
                grad[:, 2] += sign[2] * w[:, 0] * w[:, 1] * v
        return grad / self.voxel_size

    def normals(self, points: Any, *, method: str = "central") -> np.ndarray:
        """Unit outward normals ``∇φ / |∇φ|`` at world positions (see :meth:`gradient`).

        Returns
        -------
        normals : (M, 3) float64, unit length, pointing towards increasing φ (out of
            the fluid); ``(0, 0, 0)`` where the gradient vanishes (φ clamped, far from
            the surface).
        """
        grad = self.gradient(points, method=method)
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        return np.divide(grad, norm, out=np.zeros_like(grad), where=norm > 0)

    def to_dense(self, *, max_points: int = DENSE_LIMIT) -> tuple[np.ndarray, float, np.ndarray]:
        """The stored region as one dense array (for small domains).

        Returns
        -------
        origin : (3,) float64, world position of ``values[0, 0, 0]``.
        spacing : float, ``h``.
        values : (X, Y, Z) float32, φ in world units, indexed ``[x, y, z]``.
        """
        lo, hi = self.grid.bounds_points()
        shape = hi - lo
        if int(np.prod(shape)) > max_points:
            raise InputError(
                f"to_dense would allocate {tuple(int(s) for s in shape)} = {int(np.prod(shape)):,} points "
                f"(> max_points={max_points:,}); sample() the region you need instead"
            )
        values = np.full(tuple(int(s) for s in shape), self.band, dtype=np.float32)
        b = self.grid.block
        for key_i, c in enumerate(self.grid.coords):
            s = c * b - lo
            values[s[0] : s[0] + b, s[1] : s[1] + b, s[2] : s[2] + b] = self.grid.data[key_i]
        origin = (lo + self.origin_index).astype(np.float64) * self.voxel_size
        return origin, self.voxel_size, values

    # ------------------------------------------------------------ constructors
    @classmethod
    def from_dense(
        cls,
        values: np.ndarray,
        origin: Any,
        voxel_size: float,
        *,
        band: float | None = None,
        stats: dict[str, Any] | None = None,
    ) -> "Self":
        """Wrap a sampled SDF.

        Parameters
        ----------
        values : (X, Y, Z) float, φ in world units (negative inside) at
            ``origin + (i, j, k) · voxel_size``.
        origin : (3,) float, world position of ``values[0, 0, 0]``; must be a whole
            multiple of ``voxel_size`` (nodes sit at ``N · h``).
        voxel_size : float, spacing ``h``.
        band : float or None, world units; default ``max |values|``. Values are
            clamped to ``±band`` and blocks equal to ``+band`` everywhere are dropped.
        """
        h = check_voxel_size(voxel_size)
        values = np.asarray(values)
        if values.ndim != 3 or min(values.shape) < 1:
            raise InputError(f"values must be a non-empty 3-D array, got shape {values.shape}")
        if not np.issubdtype(values.dtype, np.floating) or not np.isfinite(values).all():
            raise InputError("values must be finite floats")
        o = np.asarray(origin, dtype=np.float64).reshape(3) / h
        oi = np.rint(o).astype(np.int64)
        if np.abs(o - oi).max() > 1e-6:
            raise InputError(f"origin {tuple(np.asarray(origin).tolist())} is not a whole multiple of voxel_size={h}")
        if band is None:
            band = float(np.abs(values).max()) or h
        band = check_voxel_size(band, name="band")
        v = np.clip(values.astype(np.float32), -band, band)
        shape = np.asarray(v.shape)
        nb = -(-shape // BLOCK)
        padded = np.full(tuple(nb * BLOCK), band, dtype=np.float32)
        padded[: shape[0], : shape[1], : shape[2]] = v
        blocks = padded.reshape(nb[0], BLOCK, nb[1], BLOCK, nb[2], BLOCK).transpose(0, 2, 4, 1, 3, 5)
        blocks = blocks.reshape(-1, BLOCK, BLOCK, BLOCK)
        coords = np.stack(np.meshgrid(*(np.arange(n) for n in nb), indexing="ij"), axis=-1).reshape(-1, 3)
        keep = (blocks < band).any(axis=(1, 2, 3))
        grid = BlockGrid.from_blocks(coords[keep], blocks[keep], fill=band)
        return cls(grid, h, oi, band, dict(stats or {}))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(voxel_size={self.voxel_size:g}, blocks={len(self.grid)}, "
            f"band={self.band:g}, origin_index={tuple(int(x) for x in self.origin_index)})"
        )
