"""Slow, obviously correct references that only the tests use (the fast paths are the library's)."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from o3d_fluidsurf.engine.features import poly6
from o3d_fluidsurf.engine.pruning import WINDOW_FINE
from pipelines.benchmarks.bench_mesh import same_mesh

__all__ = [
    "cell_features_reference",
    "mesh_distance_reference",
    "node_windows",
    "same_mesh",  # the mesh comparison bench_mesh.py checks its two paths with: one definition for both
    "tanh32_array",
    "window_counts_reference",
]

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


def node_windows(x: Any, n: int) -> Any:
    """Every node's 8³ input window of dense boxes, as the per-node form takes them.

    x : (B, C, E, E, E) torch tensor of boxes; node ``(i, j, k)`` of box ``b`` (each index
    in ``[0, n)``) starts at cell ``(i, j, k)``. Returns (B·n³, C, 8, 8, 8), box-major.
    """
    import itertools

    import torch

    return torch.stack(
        [
            x[b, :, i : i + 8, j : j + 8, k : k + 8]
            for b in range(x.shape[0])
            for i, j, k in itertools.product(range(n), repeat=3)
        ]
    )


def mesh_distance_reference(vertices: np.ndarray, triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Reference: Open3D's signed distance (negative inside) of world ``points (M, 3)``."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),  # type: ignore[call-overload]
        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),  # type: ignore[call-overload]
    )
    return scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)  # type: ignore[call-overload]


def tanh32_array(x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """The compiled heads' rational ``tanh`` (:func:`o3d_fluidsurf.kernels.network.tanh32`)
    over ``x`` (N,) float32 into ``out`` (N,) float32; compiled here, since only the tests call it."""
    return _tanh32_kernel()(x, out)


@functools.cache
def _tanh32_kernel() -> Any:
    from numba import njit

    from o3d_fluidsurf.kernels.network import tanh32

    @njit(error_model="numpy", fastmath={"contract"})
    def run(x, out):  # type: ignore[no-untyped-def]
        for i in range(x.shape[0]):
            out[i] = tanh32(x[i])
        return out

    return run
