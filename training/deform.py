"""Analytic bodies pushed through smooth volume-preserving maps (v2 training data).

Particles of real flows are arranged anisotropically where the flow stretches the fluid
(a sheet one cell thick: particles far apart along it and crowded across). This module
builds such bodies from the analytic shapes of :mod:`training.shapes`:

* a map ``F`` that preserves volume — :class:`AffineMap` (``A = R₁ · diag(σ) · R₂`` with
  ``det A = 1`` and ``σ_max/σ_min ≤ ρ``), :class:`FourierFlow` (the time-``T`` flow of a
  divergence-free field made of a few low Fourier modes, integrated with RK4) or a
  :class:`RigidMap` (rotation + translation, used to check the target);
* the deformed body ``F(B)``: its particles are the base body's particles mapped forward
  (the arrangement a flow would advect), and its target SDF is the exact distance to a
  fine triangle mesh of ``F(∂B)`` (Open3D's ``RaycastingScene``), signed by the base
  body's inside test at the pre-image ``F⁻¹(y)``.

The mesh of ``∂B`` is parametric (:func:`surface_mesh`): surfaces of revolution with the
caps' sharp rims and the cone's apex represented exactly, segments short enough that the
chord error is below ``MESH_TOL``. For a rigid map the mesh SDF therefore equals the
analytic one to ~0.003Δx (tested); an affine map scales the error by at most ``σ_max``;
a smooth flow adds the flatness error of the mapped triangles, ``~e²‖D²F‖/8`` for edges
``e``, below 0.005Δx for the modes used (wavelengths ≥ 16Δx).

Everything is in cell units (Δx = 1).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .shapes import CappedCone, CappedCylinder, Shape, Shell, SolidShape, Sphere, Torus

__all__ = [
    "MESH_EDGE",
    "MESH_TOL",
    "surface_mesh",
    "RigidMap",
    "AffineMap",
    "FourierFlow",
    "random_affine",
    "random_flow",
    "MeshBody",
    "DeformedBody",
]

#: Longest edge of the parametric surface mesh before mapping, Δx.
MESH_EDGE = 0.25
#: Largest chord error (distance between a polygon edge and its circular arc), Δx.
MESH_TOL = 0.002


# --------------------------------------------------------------------------- meshes


def _circle_segments(radius: float, edge: float, tol: float, minimum: int = 8) -> int:
    """Segments of a full circle of ``radius`` with edges ≤ ``edge`` and chord error ≤ ``tol``."""
    if radius <= 0.0:
        return 1
    n = math.ceil(2.0 * math.pi * radius / edge)
    if tol < radius:
        n = max(n, math.ceil(math.pi / math.acos(1.0 - tol / radius)))
    return max(n, minimum)


def _segment(a: tuple[float, float], b: tuple[float, float], edge: float) -> np.ndarray:
    """Points from ``a`` to ``b`` (``b`` excluded) in the (ρ, z) plane, spacing ≤ edge."""
    n = max(1, math.ceil(math.hypot(b[0] - a[0], b[1] - a[1]) / edge))
    t = np.arange(n)[:, None] / n
    return (1.0 - t) * np.asarray(a) + t * np.asarray(b)


def _arc(cx: float, cz: float, r: float, t0: float, t1: float, edge: float, tol: float) -> np.ndarray:
    """Points of the arc ``(cx + r cos t, cz + r sin t)``, ``t`` from t0 to t1 (t1 excluded)."""
    full = _circle_segments(r, edge, tol)
    n = max(1, math.ceil(full * abs(t1 - t0) / (2.0 * math.pi)))
    t = t0 + (t1 - t0) * np.arange(n) / n
    return np.stack([cx + r * np.cos(t), cz + r * np.sin(t)], -1)


def _revolve(profile: np.ndarray, closed: bool, edge: float, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about local z of the (ρ, z) polyline ``profile`` (P, 2).

    An open profile must start and end on the axis (ρ = 0: poles); a closed one (torus)
    must stay off it. Returns local vertices (V, 3) float64 and triangles (T, 3) int64.
    """
    rho = profile[:, 0]
    n = _circle_segments(float(rho.max()), edge, tol)
    th = 2.0 * np.pi * np.arange(n) / n
    cs, sn = np.cos(th), np.sin(th)
    verts, start = [], []
    count = 0
    for r, z in profile:
        start.append(count)
        if r <= 0.0:
            verts.append(np.array([[0.0, 0.0, z]]))
            count += 1
        else:
            verts.append(np.stack([r * cs, r * sn, np.full(n, z)], -1))
            count += n
    faces = []
    idx = np.arange(n)
    nxt = (idx + 1) % n
    pairs = [(j, j + 1) for j in range(len(profile) - 1)]
    if closed:
        pairs.append((len(profile) - 1, 0))
    for j, k in pairs:
        pj, pk = rho[j] <= 0.0, rho[k] <= 0.0
        a, b = start[j], start[k]
        if pj and pk:
            continue
        if pj:
            faces.append(np.stack([np.full(n, a), b + idx, b + nxt], -1))
        elif pk:
            faces.append(np.stack([a + idx, a + nxt, np.full(n, b)], -1))
        else:
            faces.append(np.stack([a + idx, a + nxt, b + idx], -1))
            faces.append(np.stack([a + nxt, b + nxt, b + idx], -1))
    return np.concatenate(verts), np.concatenate(faces).astype(np.int64)


def _local_profile(shape: SolidShape, edge: float, tol: float) -> tuple[np.ndarray, bool]:
    if isinstance(shape, Sphere):
        r = shape.radius
        pts = _arc(0.0, 0.0, r, -0.5 * np.pi, 0.5 * np.pi, edge, tol)
        return np.vstack([pts, [[0.0, r]]]), False
    if isinstance(shape, CappedCylinder):
        r, h = shape.radius, shape.half_height
        pts = [_segment((0.0, -h), (r, -h), edge), _segment((r, -h), (r, h), edge), _segment((r, h), (0.0, h), edge)]
        return np.vstack(pts + [np.array([[0.0, h]])]), False
    if isinstance(shape, CappedCone):
        r1, r2, h = shape.r_bottom, shape.r_top, shape.half_height
        corners = [(0.0, -h), (r1, -h), (r2, h), (0.0, h)]
        corners = [c for i, c in enumerate(corners) if i == 0 or c != corners[i - 1]]  # pointed ends
        pts = [_segment(corners[i], corners[i + 1], edge) for i in range(len(corners) - 1)]
        return np.vstack(pts + [np.array([corners[-1]])]), False
    if isinstance(shape, Torus):
        return _arc(shape.major, 0.0, shape.minor, 0.0, 2.0 * np.pi, edge, tol), True
    raise ValueError(f"no parametric mesh for {type(shape).__name__}")


def surface_mesh(shape: Shape, edge: float = MESH_EDGE, tol: float = MESH_TOL) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of ``∂shape`` in world coordinates: ``(vertices (V,3) float64, triangles (T,3) int64)``.

    Sphere, capped cylinder, capped cone, torus, and :class:`~training.shapes.Shell` of
    those (outer surface plus the exact erosion's surface). Edges are ≤ ``edge`` along
    the profile and around the axis at the largest radius; every circle is split so that
    its chord error is ≤ ``tol``. Caps, rims and apexes are exact.
    """
    if isinstance(shape, Shell):
        if shape.exact is False or not isinstance(shape.shape, SolidShape):
            raise ValueError("surface_mesh needs an exact Shell of a solid shape")
        v, f = surface_mesh(shape.shape, edge, tol)
        if shape.inner is None:
            return v, f
        vi, fi = surface_mesh(shape.inner, edge, tol)
        return np.vstack([v, vi]), np.vstack([f, fi[:, ::-1] + v.shape[0]])
    profile, closed = _local_profile(shape, edge, tol)  # type: ignore[arg-type]
    v, f = _revolve(profile, closed, edge, tol)
    if isinstance(shape, Sphere):
        return v + shape.center, f
    return v @ shape.rotation.T + shape.center, f  # type: ignore[attr-defined]


# --------------------------------------------------------------------------- maps


class RigidMap:
    """``F(x) = R x + t`` (distance-preserving; the check of the mesh target)."""

    def __init__(self, rotation: np.ndarray, translation: np.ndarray) -> None:
        self.matrix = np.asarray(rotation, dtype=np.float64)
        self.offset = np.asarray(translation, dtype=np.float64)

    def forward(self, x: np.ndarray) -> np.ndarray:
        return x @ self.matrix.T + self.offset

    def inverse(self, y: np.ndarray) -> np.ndarray:
        return (y - self.offset) @ np.linalg.inv(self.matrix).T

    def stretch_bound(self) -> float:
        return float(np.linalg.svd(self.matrix, compute_uv=False).max())


class AffineMap(RigidMap):
    """``F(x) = A (x − c) + c`` with ``det A = 1`` (volume-preserving)."""

    def __init__(self, matrix: np.ndarray, centre: np.ndarray) -> None:
        a = np.asarray(matrix, dtype=np.float64)
        c = np.asarray(centre, dtype=np.float64)
        super().__init__(a, c - a @ c)


def random_affine(rng: np.random.Generator, centre: np.ndarray, ratio: tuple[float, float]) -> AffineMap:
    """Random ``A = R₁ diag(σ) R₂``, ``∏σ = 1``, ``σ_max/σ_min`` log-uniform in ``ratio``.

    ``log σ`` = ``(x_min, x_min + wL, x_min + L)`` with ``L = log(σ_max/σ_min)``, ``w``
    uniform in [0, 1] and ``x_min = −(1 + w)L/3``: ``w = 0`` stretches along one axis
    (bodies become filaments), ``w = 1`` compresses one axis (bodies become sheets).
    """
    lo, hi = (float(v) for v in ratio)
    if not 1.0 <= lo <= hi:
        raise ValueError(f"affine stretch ratio range must satisfy 1 ≤ lo ≤ hi, got {ratio!r}")
    big_l = math.log(lo) if lo == hi else float(rng.uniform(math.log(lo), math.log(hi)))
    w = float(rng.random())
    x_min = -(1.0 + w) * big_l / 3.0
    sigma = np.exp([x_min, x_min + w * big_l, x_min + big_l])
    r1 = Rotation.random(rng=rng).as_matrix()
    r2 = Rotation.random(rng=rng).as_matrix()
    return AffineMap(r1 @ np.diag(sigma) @ r2, centre)


class FourierFlow:
    """Time-``T`` flow of ``u(x) = Σ_m cos(k_m·x + θ_m) (k_m × b_m)``.

    ``u`` is the curl of the vector potential ``Σ_m b_m sin(k_m·x + θ_m)``, hence exactly
    divergence-free: ``∇·u = −Σ_m sin(·) k_m·(k_m × b_m) = 0``. The amplitudes are scaled
    so that ``Σ_m |k_m| |k_m × b_m| = 1``, a bound on ``‖∇u‖``: a material line stretches
    by at most ``e^T`` (and shrinks by at most ``e^−T``). Integrated with classical RK4,
    ``steps`` equal steps (``dt·‖∇u‖ ≤ 0.1`` by default: the map's volume error is
    ~1e-7). ``inverse`` integrates ``−u`` back.
    """

    def __init__(self, k: np.ndarray, b: np.ndarray, theta: np.ndarray, time: float, dt: float = 0.1) -> None:
        self.k = np.asarray(k, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
        self.theta = np.asarray(theta, dtype=np.float64).reshape(-1)
        self.v = np.cross(self.k, b)  # velocity amplitude per mode
        g = float(np.sum(np.linalg.norm(self.k, axis=1) * np.linalg.norm(self.v, axis=1)))
        if not g > 0.0:
            raise ValueError("FourierFlow needs at least one mode with k × b ≠ 0")
        self.v /= g
        self.time = float(time)
        self.steps = max(1, math.ceil(abs(self.time) / dt))

    def velocity(self, x: np.ndarray) -> np.ndarray:
        return np.cos(x @ self.k.T + self.theta) @ self.v

    def _integrate(self, x: np.ndarray, sign: float) -> np.ndarray:
        x = np.array(x, dtype=np.float64)
        h = sign * self.time / self.steps
        for _ in range(self.steps):
            k1 = self.velocity(x)
            k2 = self.velocity(x + 0.5 * h * k1)
            k3 = self.velocity(x + 0.5 * h * k2)
            k4 = self.velocity(x + h * k3)
            x += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    def forward(self, x: np.ndarray) -> np.ndarray:
        return self._integrate(x, 1.0)

    def inverse(self, y: np.ndarray) -> np.ndarray:
        return self._integrate(y, -1.0)

    def stretch_bound(self) -> float:
        return math.exp(abs(self.time))


def random_flow(
    rng: np.random.Generator, modes: tuple[int, int], wavelength: tuple[float, float], time: tuple[float, float]
) -> FourierFlow:
    """A :class:`FourierFlow` of ``modes`` (inclusive range) random modes.

    Each mode: direction uniform on the sphere, wavelength ``2π/|k|`` log-uniform in
    ``wavelength`` (Δx), ``b`` standard normal, phase uniform; ``T`` uniform in ``time``.
    """
    m = int(rng.integers(int(modes[0]), int(modes[1]) + 1))
    d = rng.standard_normal((m, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lam = np.exp(rng.uniform(math.log(wavelength[0]), math.log(wavelength[1]), m))
    k = d * (2.0 * np.pi / lam)[:, None]
    b = rng.standard_normal((m, 3))
    theta = rng.uniform(0.0, 2.0 * np.pi, m)
    return FourierFlow(k, b, theta, float(rng.uniform(*time)))


# --------------------------------------------------------------------------- mesh bodies


def _threads() -> int:
    try:
        return max(0, int(os.environ.get("OMP_NUM_THREADS", "0")))
    except ValueError:
        return 0


class MeshBody(Shape):
    """A body given by a closed triangle mesh of its surface and an inside test.

    ``sdf(y) = ±dist(y, mesh)``: the unsigned distance is exact to the mesh (Open3D
    ``RaycastingScene.compute_distance``, float32), the sign is ``inside(y)`` (negative
    inside). :meth:`band` is a cheap conservative test ``|φ| ≤ band`` from the distance
    to the nearest mesh vertex, which exceeds the mesh distance by less than the longest
    edge.
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, inside: Callable[[np.ndarray], np.ndarray]) -> None:
        import open3d as o3d

        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self._inside = inside
        # Cell coordinates of a training body are O(10–100): float32 keeps ~1e-5Δx.
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(self.vertices.astype(np.float32)), o3d.core.Tensor(self.triangles.astype(np.uint32))
        )
        e = self.vertices[self.triangles]
        self.max_edge = float(np.max(np.linalg.norm(e - np.roll(e, 1, axis=1), axis=-1)))
        self._tree = cKDTree(self.vertices)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance to the mesh, ``(M,) float64``."""
        import open3d as o3d

        p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        if p.shape[0] == 0:
            return np.zeros(0)
        return self._scene.compute_distance(o3d.core.Tensor(p), nthreads=_threads()).numpy().astype(np.float64)

    def inside(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(self._inside(np.asarray(points, dtype=np.float64)), dtype=bool)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        d = self.distance(p)
        return np.where(self.inside(p), -d, d)

    def band(self, points: np.ndarray, width: float) -> np.ndarray:
        """``(M,) bool``, true for every point with ``|φ| ≤ width`` (and a few more)."""
        d, _ = self._tree.query(np.asarray(points, dtype=np.float64), k=1, distance_upper_bound=width + self.max_edge)
        return np.isfinite(d)

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


class DeformedBody(MeshBody):
    """``F(base)`` for a meshable base body (shape or shell) and a bijective map ``F``.

    The sign of ``φ`` at ``y`` is the base body's at ``F⁻¹(y)``.
    """

    def __init__(self, base: Shape, fmap, *, edge: float = MESH_EDGE, tol: float = MESH_TOL) -> None:
        self.base = base
        self.map = fmap
        v, f = surface_mesh(base, edge, tol)
        super().__init__(fmap.forward(v), f, lambda y: base.sdf(fmap.inverse(y)) < 0.0)

    def __repr__(self) -> str:
        return f"DeformedBody({self.base!r}, {type(self.map).__name__})"
