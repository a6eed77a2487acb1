"""Cutting a triangle mesh to a box (``MeshOptions.aabb``, the CLI's ``--mesh-aabb-min/max``), as splashsurf does."""

from __future__ import annotations

from typing import Any

import numpy as np

from o3d_fluidsurf.params import check_aabb

__all__ = ["clip_to_aabb"]


def clip_to_aabb(vertices: np.ndarray, faces: np.ndarray, lower: Any, upper: Any) -> tuple[np.ndarray, np.ndarray]:
    """Cut a triangle mesh to a box: triangles outside go, crossing ones are clipped at its planes.

    Each of the six planes in turn: a triangle with all three vertices inside (on the
    plane counts as inside) is kept, one with none inside goes, and one that crosses is
    replaced by its inside part (one triangle, or two for a quadrilateral), winding
    kept. The new vertex on an edge is computed once per edge, so triangles that shared
    the edge share it: the clipped mesh stays connected, and open only along the cut.

    Parameters
    ----------
    vertices : (V, 3) float64, world units; faces : (F, 3) int.
    lower, upper : the box's corners (see :func:`o3d_fluidsurf.params.check_aabb`).

    Returns
    -------
    vertices : (V', 3) float64, only those used; faces : (F', 3) int64 (possibly empty).
    """
    lo, hi = check_aabb(lower, upper, name="mesh_aabb")
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    for axis in range(3):
        for bound, sign in ((lo[axis], 1.0), (hi[axis], -1.0)):
            if f.shape[0] == 0:
                break
            v, f = _clip_plane(v, f, axis, bound, sign)
    if f.shape[0] == 0:
        return np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64)
    used = np.zeros(v.shape[0], bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return v[used], remap[f]


def _clip_plane(v: np.ndarray, f: np.ndarray, axis: int, bound: float, sign: float) -> tuple[np.ndarray, np.ndarray]:
    """Keep the part of the mesh with ``sign · (x[axis] − bound) ≥ 0``."""
    dist = sign * (v[:, axis] - bound)
    inside = dist >= 0.0
    n_in = inside[f].sum(axis=1)
    keep = f[n_in == 3]
    cross = f[(n_in == 1) | (n_in == 2)]
    if cross.shape[0] == 0:
        return v, keep
    ins = inside[cross]
    ones = ins.sum(axis=1) == 1
    # rotate each crossing triangle so that its lone vertex (the one inside for one
    # inside, the one outside for two inside) comes first; rotation keeps the winding
    lone = np.where(ones, np.argmax(ins, axis=1), np.argmin(ins, axis=1))
    idx = (lone[:, None] + np.arange(3)[None]) % 3
    tri = np.take_along_axis(cross, idx, axis=1)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    # new vertices on edges a-b and a-c (one of their ends is inside, the other not)
    edges = np.concatenate([np.stack([a, b], 1), np.stack([a, c], 1)])
    ekey = np.sort(edges, axis=1)
    uniq, inv = np.unique(ekey, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    d0, d1 = dist[uniq[:, 0]], dist[uniq[:, 1]]
    t = d0 / (d0 - d1)  # d0, d1 have opposite signs (one ≥ 0, one < 0)
    new = v[uniq[:, 0]] + t[:, None] * (v[uniq[:, 1]] - v[uniq[:, 0]])
    new[:, axis] = bound  # exactly on the plane
    base = v.shape[0]
    ab = base + inv[: len(tri)]
    ac = base + inv[len(tri) :]
    one = ones
    tris = [keep, np.stack([a[one], ab[one], ac[one]], 1)]
    two = ~one  # b, c inside, a outside: quad b, c, ac, ab
    tris += [np.stack([ab[two], b[two], c[two]], 1), np.stack([ab[two], c[two], ac[two]], 1)]
    out = np.concatenate(tris)
    v2 = np.concatenate([v, new])
    # drop triangles collapsed onto the plane (a vertex exactly on it gives a zero-area sliver)
    ok = (out[:, 0] != out[:, 1]) & (out[:, 1] != out[:, 2]) & (out[:, 0] != out[:, 2])
    out = out[ok]
    area2 = np.linalg.norm(np.cross(v2[out[:, 1]] - v2[out[:, 0]], v2[out[:, 2]] - v2[out[:, 0]]), axis=1)
    return v2, out[area2 > 0.0]
