"""Slow, obviously correct references that only the tests use (the fast paths are the library's)."""

from __future__ import annotations

import numpy as np

from o3d_fluidsurf.engine.features import poly6
from o3d_fluidsurf.engine.pruning import WINDOW_FINE

_HALF = WINDOW_FINE // 2


def cell_features_reference(u: np.ndarray, inv_rho: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Brute-force ``m_c = Σ_p W(|c + ½ − u_p|) / ρ_p`` at the given cells.

    u : (N, 3) float64, particles in cell units; inv_rho : (N,) float64;
    cells : (M, 3) int64, cell indices. Returns m : (M,) float64.
    """
    centres = np.asarray(cells, dtype=np.float64) + 0.5
    out = np.zeros(centres.shape[0])
    for i in range(0, centres.shape[0], 2048):
        d2 = ((centres[i : i + 2048, None, :] - u[None, :, :]) ** 2).sum(axis=-1)
        out[i : i + 2048] = poly6(d2) @ inv_rho
    return out


def window_counts_reference(fine_cells: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Brute-force counts: distinct occupied fine cells in ``[N−8, N+8)³`` for each node.

    fine_cells : (N, 3) int64, fine cell of each particle; nodes : (M, 3) int64. Returns (M,) int64.
    """
    occ = np.unique(fine_cells, axis=0)
    out = np.empty(nodes.shape[0], np.int64)
    for i, n in enumerate(nodes):
        inside = ((occ >= n - _HALF) & (occ < n + _HALF)).all(axis=1)
        out[i] = int(inside.sum())
    return out


def same_mesh(va: np.ndarray, fa: np.ndarray, vb: np.ndarray, fb: np.ndarray, atol: float) -> bool:
    """Are two meshes the same up to vertex relabelling, triangle order and ``atol`` in positions?

    Vertices are matched by sorting their positions, which is well defined when no two
    vertices of a mesh lie within ``atol`` of each other (true for marching cubes); a
    triangle is compared as the cyclic sequence of its vertices, so orientation counts.
    """
    if va.shape != vb.shape or fa.shape != fb.shape:
        return False
    oa, ob = np.lexsort(va.T[::-1]), np.lexsort(vb.T[::-1])
    if not np.allclose(va[oa], vb[ob], rtol=0.0, atol=atol):
        return False
    rank_a = np.empty(len(va), np.int64)
    rank_a[oa] = np.arange(len(va))
    rank_b = np.empty(len(vb), np.int64)
    rank_b[ob] = np.arange(len(vb))

    def canonical(f: np.ndarray) -> np.ndarray:
        # Rotate each triangle to start at its smallest index: equal up to rotation only.
        r = np.argmin(f, axis=1)
        idx = (r[:, None] + np.arange(3)[None]) % 3
        c = np.take_along_axis(f, idx, axis=1)
        return c[np.lexsort(c.T[::-1])]

    return bool(np.array_equal(canonical(rank_a[fa]), canonical(rank_b[fb])))


def mesh_distance_reference(vertices: np.ndarray, triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Reference: Open3D's signed distance (negative inside) of world ``points (M, 3)``."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),  # type: ignore[call-overload]
        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),  # type: ignore[call-overload]
    )
    return scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)  # type: ignore[call-overload]
