"""Sparse particle configurations and their target: a union of radius-Δx spheres (v2 data).

Pairs, lines and small clusters of particles 1–5Δx apart; for spray (issue #25) also planes
(a jittered square patch of particles ``s`` apart) and clouds (random droplets of 1–20
particles each, the droplets 1–5Δx apart). The target is the same as the
isolated particles' (paper §3.4): the union of spheres of radius Δx around the
particles, so two particles join exactly below 2Δx. Closer than 2Δx the spheres overlap
and ``min_k |x − c_k| − r`` is no longer the distance inside the union (it underrates
the depth near the neck); :class:`SphereUnion` computes the exact one.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .shapes import Shape

__all__ = ["SphereUnion", "sample_sparse", "SPARSE_KINDS"]

SPARSE_KINDS = ("pair", "line", "cluster", "plane", "cloud")
# A boundary point lying on another sphere (within this, Δx) still counts as exposed.
_EXPOSED_TOL = 1e-9
# Closer than this (× radius) to the axis of two balls, the point is on the axis (its rim direction is arbitrary).
_AXIS_TOL = 1e-9


class SphereUnion(Shape):
    """Union of equal balls of ``radius`` around ``centers`` (K, 3), with its exact SDF.

    Outside the union ``φ = min_k |x − c_k| − r`` (the nearest point of the nearest ball
    is on the union's boundary). Inside, the nearest boundary point lies on an exposed
    spherical patch: either at a radial projection ``c_k + r (x − c_k)/|x − c_k|``, or
    on the patch's rim — at the point of an intersection circle nearest to ``x``, or at
    a corner where three spheres meet. ``φ`` is minus the distance to the nearest of
    these candidates that lies in no other ball's interior.
    """

    def __init__(self, centers: np.ndarray, radius: float) -> None:
        c = np.array(centers, dtype=np.float64).reshape(-1, 3)
        if c.shape[0] == 0 or not np.all(np.isfinite(c)):
            raise ValueError(f"centers must be a finite (K, 3) array with K ≥ 1, got shape {c.shape}")
        r = float(radius)
        if not (r > 0.0 and math.isfinite(r)):
            raise ValueError(f"radius must be finite and > 0, got {radius!r}")
        self.centers, self.radius = c, r
        self._tree = cKDTree(c)
        k = c.shape[0]
        self._pairs = [(i, j) for i, j in itertools.combinations(range(k), 2) if np.linalg.norm(c[i] - c[j]) < 2 * r]
        linked = set(self._pairs)
        corners = []
        for i, j, m in itertools.combinations(range(k), 3):
            if (i, j) in linked and (i, m) in linked and (j, m) in linked:
                corners.extend(self._three_sphere_points(c[i], c[j], c[m], r))
        self._corners = np.asarray(corners, dtype=np.float64).reshape(-1, 3)

    @staticmethod
    def _three_sphere_points(a: np.ndarray, b: np.ndarray, c: np.ndarray, r: float) -> list[np.ndarray]:
        # Equal radii: the points are on the line through the circumcentre of abc,
        # normal to its plane, at height sqrt(r² − R²) (R the circumradius).
        ab, ac = b - a, c - a
        n = np.cross(ab, ac)
        nn = float(n @ n)
        if nn < 1e-18:
            return []
        cc = a + (np.cross(n, ab) * (ac @ ac) + np.cross(ac, n) * (ab @ ab)) / (2.0 * nn)
        h2 = r * r - float((cc - a) @ (cc - a))
        if h2 < 0.0:
            return []
        u = n / math.sqrt(nn)
        h = math.sqrt(h2)
        return [cc + h * u, cc - h * u]

    def _exposed(self, q: np.ndarray, skip: tuple[int, ...]) -> np.ndarray:
        """(M,) bool: points ``q`` (M, 3) not strictly inside any ball except ``skip``."""
        d = np.linalg.norm(q[:, None, :] - self.centers[None], axis=-1)
        if skip:
            d[:, list(skip)] = np.inf
        return d.min(axis=1) >= self.radius - _EXPOSED_TOL

    def sdf(self, points: np.ndarray) -> np.ndarray:
        x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        r = self.radius
        d, _ = self._tree.query(x, k=1)
        phi = d - r
        inside = np.flatnonzero(phi < 0.0)
        if inside.size == 0 or (not self._pairs):
            return phi  # disjoint balls: min formula exact everywhere
        y = x[inside]
        best = np.full(y.shape[0], np.inf)
        for k, c in enumerate(self.centers):
            v = y - c
            n = np.linalg.norm(v, axis=1, keepdims=True)
            v = np.where(n > 0.0, v / np.maximum(n, 1e-300), np.array([1.0, 0.0, 0.0]))
            p = c + r * v
            ok = self._exposed(p, (k,))
            best = np.where(ok, np.minimum(best, np.linalg.norm(y - p, axis=1)), best)
        for i, j in self._pairs:
            ci, cj = self.centers[i], self.centers[j]
            u = cj - ci
            dist = float(np.linalg.norm(u))
            u /= dist
            m = ci + 0.5 * dist * u
            rho = math.sqrt(max(r * r - 0.25 * dist * dist, 0.0))
            w = (y - m) - ((y - m) @ u)[:, None] * u
            nw = np.linalg.norm(w, axis=1, keepdims=True)
            e = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
            # on (or within rounding of) the axis every rim point is equally near: w's direction
            # is rounding noise there and need not be normal to u (a q off the rim, nearer than
            # any boundary point); so a fixed normal below 1e-9 r, and w made normal to u again
            w = np.where(nw > _AXIS_TOL * r, w / np.maximum(nw, 1e-300), e / np.linalg.norm(e))
            w -= (w @ u)[:, None] * u
            w /= np.linalg.norm(w, axis=1, keepdims=True)
            q = m + rho * w
            ok = self._exposed(q, (i, j))
            best = np.where(ok, np.minimum(best, np.linalg.norm(y - q, axis=1)), best)
        if self._corners.shape[0]:
            ok = self._exposed(self._corners, ())
            if ok.any():
                dc = np.linalg.norm(y[:, None, :] - self._corners[ok][None], axis=-1).min(axis=1)
                best = np.minimum(best, dc)
        phi[inside] = -best
        return phi

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.centers.min(axis=0) - self.radius, self.centers.max(axis=0) + self.radius

    def __repr__(self) -> str:
        return f"SphereUnion({self.centers.shape[0]} centres, radius={self.radius:g})"


def sample_sparse(
    rng: np.random.Generator,
    kind: str,
    spacing: tuple[float, float],
    count: tuple[int, int],
    *,
    jitter: float = 0.1,
    radius: float = 1.0,
    plane_size: tuple[int, int] = (3, 6),
    droplets: tuple[int, int] = (2, 8),
    droplet_size: tuple[int, int] = (1, 20),
    droplet_spacing: tuple[float, float] = (0.7, 1.1),
) -> tuple[np.ndarray, SphereUnion]:
    """One sparse configuration (cell units) and its target.

    * ``pair``: two particles ``s`` apart, ``s`` uniform in ``spacing``;
    * ``line``: ``n`` (uniform in ``count``) particles on a line, spacing ``s``, each moved
      by a displacement uniform in a ball of ``jitter·s``;
    * ``cluster``: ``n`` particles grown one at a time, each ``s`` (drawn afresh) from a
      random earlier one and at least ``spacing[0]`` from all of them;
    * ``plane``: a ``k × k`` patch (``k`` uniform in ``plane_size``) of a square lattice of
      spacing ``s``, each particle moved as the line's are;
    * ``cloud``: ``D`` droplets (uniform in ``droplets``), each ``m`` particles (uniform in
      ``droplet_size``) grown as a cluster with spacings in ``droplet_spacing`` (a droplet
      at ~1–2 particles per cell), the droplets placed one at a time, at least ``s`` (drawn
      afresh) from the nearest particle of the earlier ones (a gap of about ``s``).

    The configuration has a random orientation and a random sub-cell position.
    """
    lo, hi = (float(v) for v in spacing)
    if not 0.0 < lo <= hi:
        raise ValueError(f"spacing must satisfy 0 < lo ≤ hi, got {spacing!r}")
    if kind == "pair":
        pts = np.array([[0.0, 0.0, 0.0], [float(rng.uniform(lo, hi)), 0.0, 0.0]])
    elif kind == "line":
        n = int(rng.integers(int(count[0]), int(count[1]) + 1))
        s = float(rng.uniform(lo, hi))
        pts = np.zeros((n, 3))
        pts[:, 0] = s * np.arange(n)
        d = rng.standard_normal((n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts += d * (jitter * s * np.cbrt(rng.random((n, 1))))
    elif kind == "cluster":
        pts = _grow(rng, int(rng.integers(int(count[0]), int(count[1]) + 1)), lo, hi)
    elif kind == "plane":
        k = int(rng.integers(int(plane_size[0]), int(plane_size[1]) + 1))
        s = float(rng.uniform(lo, hi))
        g = s * np.arange(k)
        pts = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), -1).reshape(-1, 3)
        d = rng.standard_normal(pts.shape)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts += d * (jitter * s * np.cbrt(rng.random((pts.shape[0], 1))))
    elif kind == "cloud":
        pts = _cloud(rng, (lo, hi), droplets, droplet_size, droplet_spacing)
    else:
        raise ValueError(f"unknown sparse kind {kind!r}; expected one of {SPARSE_KINDS}")
    pts = pts - pts.mean(axis=0)
    pts = pts @ Rotation.random(rng=rng).as_matrix().T + rng.random(3)
    return pts, SphereUnion(pts, radius)


def _grow(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """(≤ n, 3): particles grown one at a time, each ``U(lo, hi)`` from a random earlier one and ≥ ``lo`` from all."""
    pts = np.zeros((1, 3))
    for _ in range(200 * n):
        if pts.shape[0] == n:
            break
        d = rng.standard_normal(3)
        cand = pts[int(rng.integers(pts.shape[0]))] + float(rng.uniform(lo, hi)) * d / np.linalg.norm(d)
        if np.linalg.norm(pts - cand, axis=1).min() >= lo:
            pts = np.vstack([pts, cand])
    return pts


def _cloud(
    rng: np.random.Generator,
    gap: tuple[float, float],
    droplets: tuple[int, int],
    size: tuple[int, int],
    spacing: tuple[float, float],
) -> np.ndarray:
    """Spray: droplets of ``size`` particles (spacings ``spacing``), each placed at least a gap ``U(gap)``
    from the nearest earlier particle, in a random direction from a random earlier droplet."""
    count = int(rng.integers(int(droplets[0]), int(droplets[1]) + 1))
    out = _grow(rng, int(rng.integers(int(size[0]), int(size[1]) + 1)), *spacing)
    for _ in range(count - 1):
        drop = _grow(rng, int(rng.integers(int(size[0]), int(size[1]) + 1)), *spacing)
        drop -= drop.mean(axis=0)
        d = rng.standard_normal(3)
        d /= np.linalg.norm(d)
        anchor = out[int(rng.integers(out.shape[0]))]
        want = float(rng.uniform(*gap))
        # slide the droplet out along d until its nearest particle is ``want`` from the cloud
        t = 0.0
        for _ in range(64):
            near = float(cKDTree(out).query(drop + anchor + t * d)[0].min())
            if near >= want - 1e-6:
                break
            t += want - near + 1e-3
        out = np.vstack([out, drop + anchor + t * d])
    return out
