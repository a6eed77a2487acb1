"""The neighbours stage: fixed-radius neighbour search between particles (for the densities).

The fast paths are Open3D's batched ``o3d.core.nns`` (measured fastest here) and
SciPy's ``cKDTree``; ``"brute"`` is the O(N²) reference the tests compare them to.
All return the same thing: for each query point, its neighbours within ``radius``
(strictly closer than ``radius``; the query itself included when it is a data point).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from o3d_fluidsurf._types import NeighborMethod
from o3d_fluidsurf.errors import InputError

__all__ = ["radius_pairs"]

#: Query points per batch: bounds the memory of the pair lists (~200 pairs a particle).
_CHUNK = 50_000


def radius_pairs(
    points: np.ndarray,
    radius: float,
    *,
    queries: np.ndarray | None = None,
    method: NeighborMethod = "open3d",
    chunk: int = _CHUNK,
) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """Yield the neighbour pairs of ``queries`` among ``points``, a batch at a time.

    Parameters
    ----------
    points : (N, 3) float64, the data points.
    radius : float, search radius (same unit as the points).
    queries : (Q, 3) float64 or None (then ``points``).
    method : "open3d", "scipy" or "brute".

    Yields
    ------
    start : int, index of the batch's first query.
    query : (P,) int64, query index of each pair (absolute, ``start`` included).
    neighbor : (P,) int64, data-point index of each pair.
    dist2 : (P,) float64, squared distance of each pair (``< radius²``).
    """
    if queries is None:
        queries = points
    if method == "open3d":
        yield from _open3d_pairs(points, queries, radius, chunk)
    elif method == "scipy":
        yield from _scipy_pairs(points, queries, radius, chunk)
    elif method == "brute":
        yield from _brute_pairs(points, queries, radius, max(1, min(chunk, 2_000_000 // max(len(points), 1))))
    else:
        raise InputError(f"method must be 'open3d', 'scipy' or 'brute', got {method!r}")


def _open3d_pairs(points, queries, radius, chunk):
    import open3d.core as o3c

    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(np.ascontiguousarray(points)))
    if not nns.fixed_radius_index(radius):
        raise RuntimeError("open3d could not build its fixed-radius index")
    r2 = radius * radius
    for start in range(0, len(queries), chunk):
        q = o3c.Tensor(np.ascontiguousarray(queries[start : start + chunk]))
        idx, dist2, splits = nns.fixed_radius_search(q, radius, sort=False)
        idx = idx.numpy().astype(np.int64, copy=False)
        dist2 = dist2.numpy().astype(np.float64, copy=False)
        counts = np.diff(splits.numpy().astype(np.int64))
        query = np.repeat(np.arange(start, start + len(counts), dtype=np.int64), counts)
        keep = dist2 < r2  # open3d includes the boundary; the kernel is zero there anyway
        yield start, query[keep], idx[keep], dist2[keep]


def _scipy_pairs(points, queries, radius, chunk):
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    r2 = radius * radius
    for start in range(0, len(queries), chunk):
        qtree = cKDTree(queries[start : start + chunk])
        coo = qtree.sparse_distance_matrix(tree, radius, output_type="ndarray")
        d2 = coo["v"].astype(np.float64) ** 2
        keep = d2 < r2
        yield start, coo["i"][keep].astype(np.int64) + start, coo["j"][keep].astype(np.int64), d2[keep]


def _brute_pairs(points, queries, radius, chunk):
    r2 = radius * radius
    for start in range(0, len(queries), chunk):
        q = queries[start : start + chunk]
        d2 = ((q[:, None, :] - points[None, :, :]) ** 2).sum(axis=-1)
        qi, j = np.nonzero(d2 < r2)
        yield start, qi.astype(np.int64) + start, j.astype(np.int64), d2[qi, j]
