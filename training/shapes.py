"""Analytic bodies with exact signed distance functions (docs/method.md §9, paper §3.4).

Every ``sdf`` is the exact Euclidean signed distance (negative inside), so that the
training targets ``φ/Δx`` are true distances and not merely some function with the right
zero set. Bodies with a symmetry axis use the *local* frame ``q = Rᵀ (x − c)``: the
columns of ``rotation`` are the body's local axes in world coordinates and local ``z``
is the axis of symmetry.

The four training shapes are :class:`Sphere`, :class:`CappedCylinder`,
:class:`CappedCone` and :class:`Torus`; :class:`Box` is extra (sharp-edged solids and
density tests). The three sampling strategies wrap a shape: the shape itself
("regular"), :class:`Inverted` (the fluid is a box minus the shape) and :class:`Shell`
(thin sheets). :class:`IsolatedParticles` is the target of single scattered particles.
:func:`random_shape` draws a training shape.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

__all__ = [
    "Shape",
    "SolidShape",
    "Sphere",
    "CappedCylinder",
    "CappedCone",
    "Torus",
    "Box",
    "Inverted",
    "Shell",
    "IsolatedParticles",
    "SHAPE_KINDS",
    "PARAM_RANGES",
    "SHELL_DELTA_RANGE",
    "random_shape",
    "random_shell_delta",
]

#: Names accepted by :func:`random_shape` (the four shapes of paper §3.4).
SHAPE_KINDS: tuple[str, ...] = ("sphere", "capped_cylinder", "capped_cone", "torus")

# Parameter ranges of random_shape, in multiples of Δx. Sizes (radii, half heights,
# major radius) are drawn log-uniformly so that every octave of size — and so of
# curvature, which is what the network must learn to see — gets the same share of
# bodies; a linear draw would make most bodies big and nearly flat at the window scale.
#
# * Radii and half heights from 3Δx: below the kernel support R = 3Δx a body's features
#   never reach the interior value m ≈ 1 (the partition of unity only holds where the
#   whole kernel sits in fluid), so size and density cannot be told apart; smaller
#   things are the isolated particles' business (spheres of radius Δx).
# * Up to 15Δx: over the 8Δx feature window a sphere of radius 15Δx departs from its
#   tangent plane by 4²/(2·15) ≈ 0.5Δx at the window's edge, already close to flat;
#   bigger bodies add only near-planar samples and cost particles as r³.
# * Cone top radius as a fraction 0–0.8 of the bottom radius: 0 gives true pointed
#   cones (the only shape with a vertex, as at the tip of a forming droplet); above
#   0.8 the body is nearly a cylinder, which the cylinder already covers.
# * Torus minor radius 1.5–6Δx: 1.5Δx is the thinnest filament that stays a continuous
#   strand once the 0.25Δx gap is removed (a core of radius 1.25Δx, ≈5 cells of
#   cross-section, so ≈5 particles per Δx of length at 1 ppc); above 6Δx a tube is a
#   bent cylinder. It is further capped at major − 1.5Δx so that the hole is as
#   resolvable as the tube (and the torus stays a ring torus, whose formula is exact).
#   Major radius 4–15Δx: 4Δx is the smallest that leaves room for minor 1.5 and a hole
#   of 1.5Δx with margin.
PARAM_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "sphere": {"radius": (3.0, 15.0)},
    "capped_cylinder": {"radius": (3.0, 15.0), "half_height": (3.0, 15.0)},
    "capped_cone": {"r_bottom": (3.0, 15.0), "top_fraction": (0.0, 0.8), "half_height": (3.0, 15.0)},
    "torus": {"major": (4.0, 15.0), "minor": (1.5, 6.0)},
}
# Parameters drawn uniformly rather than log-uniformly (fractions, or a range capped by
# another parameter).
_LINEAR_PARAMS = frozenset({"top_fraction", "minor"})
#: Smallest torus hole radius ``major − minor`` in Δx (see PARAM_RANGES).
_TORUS_MIN_HOLE = 1.5

#: Thin-sheet thickness δ in multiples of Δx (a default; the dataset spec can override).
#: 1Δx: with the 0.25Δx gap on both faces the particle layer is 0.5Δx thick, a monolayer
#: at 0.5–1 ppc, the thinnest sheet a FLIP/SPH simulation produces. 3Δx: a sheet as
#: thick as the kernel radius is no longer "thin" for the features (each face sees the
#: other only through the kernel's tail); thicker slabs are covered by regular bodies.
SHELL_DELTA_RANGE: tuple[float, float] = (1.0, 3.0)

# Orthonormality tolerance for rotation matrices (float64 products of a few ulps).
_ROTATION_TOL = 1e-9


# --------------------------------------------------------------------------- helpers


def _as_points(points: np.ndarray) -> np.ndarray:
    """Validate ``points`` as ``(M, 3)`` and return it as float64 (no copy if possible)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {p.shape}")
    return p


def _as_vector(v: np.ndarray, name: str) -> np.ndarray:
    a = np.array(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must be a 3-vector, got shape {np.shape(v)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a}")
    a.flags.writeable = False
    return a


def _as_rotation(rotation: np.ndarray) -> np.ndarray:
    r = np.array(rotation, dtype=np.float64)
    if r.shape != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {r.shape}")
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if not err <= _ROTATION_TOL:
        raise ValueError(f"rotation must be orthonormal (max |RᵀR − I| = {err:.3g} > {_ROTATION_TOL:g})")
    if np.linalg.det(r) <= 0.0:
        raise ValueError("rotation must be a proper rotation (det = +1), got a reflection")
    r.flags.writeable = False
    return r


def _positive(value: float, name: str, *, allow_zero: bool = False) -> float:
    v = float(value)
    ok = v >= 0.0 if allow_zero else v > 0.0
    if not (ok and math.isfinite(v)):
        bound = "≥ 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {value!r}")
    return v


def _disk_extent(axis: np.ndarray) -> np.ndarray:
    """Half-extent per world axis of a unit-radius disk with normal ``axis`` (3,)."""
    # A disk of radius r and unit normal a reaches r·sqrt(1 − a_i²) along world axis i.
    return np.sqrt(np.maximum(1.0 - axis * axis, 0.0))


# --------------------------------------------------------------------------- base classes


class Shape(ABC):
    """A body with an exact signed distance function (negative inside)."""

    @abstractmethod
    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of each point.

        Parameters
        ----------
        points : (M, 3) float64, world positions.

        Returns
        -------
        phi : (M,) float64, exact signed distance to the surface, negative inside.
        """

    @abstractmethod
    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Tight axis-aligned box of the body: ``(lo (3,) float64, hi (3,) float64)``."""


class SolidShape(Shape):
    """A closed solid with a known volume and an exact erosion (used by :class:`Shell`)."""

    @abstractmethod
    def volume(self) -> float:
        """Volume of the body (world units cubed)."""

    @abstractmethod
    def eroded(self, delta: float) -> SolidShape | None:
        """The body eroded by a ball of radius ``delta`` (the set ``{φ ≤ −δ}``).

        Returns ``None`` when nothing is left. The result is again a shape with an
        exact SDF; for sharp-edged bodies its SDF differs from ``φ + δ`` outside it.
        """


class _AxisShape(SolidShape):
    """Shared frame handling of bodies with a centre and a rotation."""

    center: np.ndarray
    rotation: np.ndarray

    def _local(self, points: np.ndarray) -> np.ndarray:
        # Row-vector form of q = Rᵀ (x − c).
        return (_as_points(points) - self.center) @ self.rotation

    @property
    def axis(self) -> np.ndarray:
        """Unit symmetry axis (local z) in world coordinates, ``(3,) float64``."""
        return self.rotation[:, 2]


# --------------------------------------------------------------------------- shapes


class Sphere(SolidShape):
    """Ball of ``radius`` around ``center``: ``φ = |x − c| − r``."""

    def __init__(self, center: np.ndarray, radius: float) -> None:
        self.center = _as_vector(center, "center")
        self.radius = _positive(radius, "radius")

    def sdf(self, points: np.ndarray) -> np.ndarray:
        return np.linalg.norm(_as_points(points) - self.center, axis=1) - self.radius

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.center - self.radius, self.center + self.radius

    def volume(self) -> float:
        return 4.0 / 3.0 * math.pi * self.radius**3

    def eroded(self, delta: float) -> Sphere | None:
        r = self.radius - _positive(delta, "delta", allow_zero=True)
        return Sphere(self.center, r) if r > 0.0 else None

    def __repr__(self) -> str:
        return f"Sphere(center={self.center.tolist()}, radius={self.radius:g})"


class CappedCylinder(_AxisShape):
    """Solid cylinder of ``radius`` along local z, ``|z| ≤ half_height``, flat caps."""

    def __init__(self, center: np.ndarray, rotation: np.ndarray, radius: float, half_height: float) -> None:
        self.center = _as_vector(center, "center")
        self.rotation = _as_rotation(rotation)
        self.radius = _positive(radius, "radius")
        self.half_height = _positive(half_height, "half_height")

    def sdf(self, points: np.ndarray) -> np.ndarray:
        q = self._local(points)
        # Distance to the cylinder = distance in the (ρ, |z|) half-plane to a rectangle.
        dx = np.hypot(q[:, 0], q[:, 1]) - self.radius
        dz = np.abs(q[:, 2]) - self.half_height
        outside = np.hypot(np.maximum(dx, 0.0), np.maximum(dz, 0.0))
        return outside + np.minimum(np.maximum(dx, dz), 0.0)

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        a = self.axis
        ext = self.half_height * np.abs(a) + self.radius * _disk_extent(a)
        return self.center - ext, self.center + ext

    def volume(self) -> float:
        return 2.0 * math.pi * self.radius**2 * self.half_height

    def eroded(self, delta: float) -> CappedCylinder | None:
        d = _positive(delta, "delta", allow_zero=True)
        r, h = self.radius - d, self.half_height - d
        return CappedCylinder(self.center, self.rotation, r, h) if r > 0.0 and h > 0.0 else None

    def __repr__(self) -> str:
        return (
            f"CappedCylinder(center={self.center.tolist()}, axis={self.axis.tolist()}, "
            f"radius={self.radius:g}, half_height={self.half_height:g})"
        )


class CappedCone(_AxisShape):
    """Cone frustum along local z: radius ``r_bottom`` at ``z = −h``, ``r_top`` at ``z = +h``.

    ``r_top = 0`` (or ``r_bottom = 0``) is a pointed cone. The SDF is Inigo Quilez's exact
    ``sdCappedCone``: the distance in the (ρ, z) half-plane to the trapezoid's slanted
    side and to the cap of the half (``z < 0`` or ``z ≥ 0``) the point lies in.
    """

    def __init__(
        self, center: np.ndarray, rotation: np.ndarray, r_bottom: float, r_top: float, half_height: float
    ) -> None:
        self.center = _as_vector(center, "center")
        self.rotation = _as_rotation(rotation)
        self.r_bottom = _positive(r_bottom, "r_bottom", allow_zero=True)
        self.r_top = _positive(r_top, "r_top", allow_zero=True)
        if self.r_bottom == 0.0 and self.r_top == 0.0:
            raise ValueError("CappedCone needs r_bottom > 0 or r_top > 0, got both 0")
        self.half_height = _positive(half_height, "half_height")

    def sdf(self, points: np.ndarray) -> np.ndarray:
        q = self._local(points)
        rho = np.hypot(q[:, 0], q[:, 1])
        z = q[:, 2]
        h, r1, r2 = self.half_height, self.r_bottom, self.r_top
        k2x, k2y = r2 - r1, 2.0 * h
        # ca: vector to the cap disk of this half; cb: vector to the slanted side segment
        # from (r2, h) to (r1, −h).
        cap = np.where(z < 0.0, r1, r2)
        ca_x = rho - np.minimum(rho, cap)
        ca_y = np.abs(z) - h
        t = np.clip(((r2 - rho) * k2x + (h - z) * k2y) / (k2x * k2x + k2y * k2y), 0.0, 1.0)
        cb_x = rho - r2 + k2x * t
        cb_y = z - h + k2y * t
        sign = np.where((cb_x < 0.0) & (ca_y < 0.0), -1.0, 1.0)
        return sign * np.sqrt(np.minimum(ca_x * ca_x + ca_y * ca_y, cb_x * cb_x + cb_y * cb_y))

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        # Convex hull of the two cap disks: take the extreme of either disk per axis.
        a, h = self.axis, self.half_height
        s = _disk_extent(a)
        bottom, top = self.center - h * a, self.center + h * a
        lo = np.minimum(bottom - self.r_bottom * s, top - self.r_top * s)
        hi = np.maximum(bottom + self.r_bottom * s, top + self.r_top * s)
        return lo, hi

    def volume(self) -> float:
        r1, r2 = self.r_bottom, self.r_top
        return 2.0 * self.half_height * math.pi / 3.0 * (r1 * r1 + r1 * r2 + r2 * r2)

    def eroded(self, delta: float) -> CappedCone | None:
        # Frustum = slab |z| ≤ h ∩ solid cone ρ ≤ m + s·z; erosion distributes over the
        # intersection of convex sets: the slab shrinks by δ, the cone's side moves δ
        # along its normal (1, −s)/√(1+s²), i.e. m drops by δ·√(1+s²).
        d = _positive(delta, "delta", allow_zero=True)
        h = self.half_height - d
        if h <= 0.0:
            return None
        s = (self.r_top - self.r_bottom) / (2.0 * self.half_height)
        m = 0.5 * (self.r_bottom + self.r_top) - d * math.sqrt(1.0 + s * s)
        z_lo, z_hi = -h, h
        r_lo, r_hi = m + s * z_lo, m + s * z_hi
        if r_lo <= 0.0 and r_hi <= 0.0:
            return None
        # The eroded cone's apex may fall inside the eroded slab: cut there (radius 0).
        if r_hi < 0.0:
            z_hi, r_hi = -m / s, 0.0
        elif r_lo < 0.0:
            z_lo, r_lo = -m / s, 0.0
        centre = self.center + 0.5 * (z_lo + z_hi) * self.axis
        return CappedCone(centre, self.rotation, r_lo, r_hi, 0.5 * (z_hi - z_lo))

    def __repr__(self) -> str:
        return (
            f"CappedCone(center={self.center.tolist()}, axis={self.axis.tolist()}, r_bottom={self.r_bottom:g}, "
            f"r_top={self.r_top:g}, half_height={self.half_height:g})"
        )


class Torus(_AxisShape):
    """Ring torus around local z: tube of radius ``minor`` around a circle of ``major``.

    ``φ = |(ρ − major, z)| − minor``, exact for ``minor < major`` (required).
    """

    def __init__(self, center: np.ndarray, rotation: np.ndarray, major: float, minor: float) -> None:
        self.center = _as_vector(center, "center")
        self.rotation = _as_rotation(rotation)
        self.major = _positive(major, "major")
        self.minor = _positive(minor, "minor")
        if not self.minor < self.major:
            # A spindle torus's inner part is not |(ρ − R, z)| − r (the formula would
            # report the self-intersection region as inside at the wrong distance).
            raise ValueError(f"Torus needs minor < major (a ring torus), got minor={minor!r}, major={major!r}")

    def sdf(self, points: np.ndarray) -> np.ndarray:
        q = self._local(points)
        return np.hypot(np.hypot(q[:, 0], q[:, 1]) - self.major, q[:, 2]) - self.minor

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        # Torus = core circle ⊕ ball(minor): support functions add.
        ext = self.major * _disk_extent(self.axis) + self.minor
        return self.center - ext, self.center + ext

    def volume(self) -> float:
        return 2.0 * math.pi**2 * self.major * self.minor**2

    def eroded(self, delta: float) -> Torus | None:
        r = self.minor - _positive(delta, "delta", allow_zero=True)
        return Torus(self.center, self.rotation, self.major, r) if r > 0.0 else None

    def __repr__(self) -> str:
        return f"Torus(center={self.center.tolist()}, axis={self.axis.tolist()}, major={self.major:g}, minor={self.minor:g})"


class Box(_AxisShape):
    """Oriented box ``|q_i| ≤ half_extents_i`` in the local frame (sharp edges and corners)."""

    def __init__(self, center: np.ndarray, rotation: np.ndarray, half_extents: np.ndarray) -> None:
        self.center = _as_vector(center, "center")
        self.rotation = _as_rotation(rotation)
        self.half_extents = _as_vector(half_extents, "half_extents")
        if not np.all(self.half_extents > 0.0):
            raise ValueError(f"half_extents must all be > 0, got {self.half_extents.tolist()}")

    def sdf(self, points: np.ndarray) -> np.ndarray:
        d = np.abs(self._local(points)) - self.half_extents
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        ext = np.abs(self.rotation) @ self.half_extents
        return self.center - ext, self.center + ext

    def volume(self) -> float:
        return float(8.0 * np.prod(self.half_extents))

    def eroded(self, delta: float) -> Box | None:
        h = self.half_extents - _positive(delta, "delta", allow_zero=True)
        return Box(self.center, self.rotation, h) if np.all(h > 0.0) else None

    def __repr__(self) -> str:
        return f"Box(center={self.center.tolist()}, half_extents={self.half_extents.tolist()})"


# --------------------------------------------------------------------------- strategies


class Inverted(Shape):
    """Fluid filling the box ``[box_lo, box_hi]`` minus ``shape`` ("inverted" strategy).

    ``sdf`` is ``−φ_shape``: the target ignores the box walls, which are an artefact of
    the sampling; samples whose feature window sees the walls must be dropped, using
    :meth:`wall_distance`. The box is the region particles fill (``bounding_box``).
    """

    def __init__(self, shape: Shape, box_lo: np.ndarray, box_hi: np.ndarray) -> None:
        if not isinstance(shape, Shape):
            raise ValueError(f"shape must be a Shape, got {type(shape).__name__}")
        self.shape = shape
        self.box_lo = _as_vector(box_lo, "box_lo")
        self.box_hi = _as_vector(box_hi, "box_hi")
        if not np.all(self.box_hi > self.box_lo):
            raise ValueError(
                f"box_hi must exceed box_lo on every axis, got {self.box_lo.tolist()} … {self.box_hi.tolist()}"
            )

    @classmethod
    def around(cls, shape: Shape, margin: float) -> Inverted:
        """The shape's bounding box enlarged by ``margin`` (world units) on every side."""
        m = _positive(margin, "margin")
        lo, hi = shape.bounding_box()
        return cls(shape, lo - m, hi + m)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        return -self.shape.sdf(points)

    def wall_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance to the nearest box wall: ``(M,) float64``, positive inside the box.

        Inside the box this is the exact Euclidean distance to the box boundary, equal to
        the smallest per-axis distance ``min_i min(x_i − lo_i, hi_i − x_i)``; so an
        axis-aligned window of half-width ``w`` around a point sees a wall exactly when
        the value is below ``w``. Outside the box it is ≤ 0.
        """
        p = _as_points(points)
        return np.minimum(p - self.box_lo, self.box_hi - p).min(axis=1)

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.box_lo.copy(), self.box_hi.copy()

    def __repr__(self) -> str:
        return f"Inverted({self.shape!r}, box_lo={self.box_lo.tolist()}, box_hi={self.box_hi.tolist()})"


class Shell(Shape):
    """Thin sheet: the layer of ``shape`` within ``delta`` of its surface.

    docs/method.md §9 writes the SDF as ``max(φ, −φ − δ)``. That is exact for smooth bodies whose
    curvature radii exceed δ (sphere, torus) but underestimates the distance near the
    inner side of sharp edges (cylinder, cone, box), where the inner boundary
    ``{φ = −δ}`` is not at distance ``φ + δ``. With ``exact=True`` (default) and a
    :class:`SolidShape`, the inner boundary is the exact erosion ``B = shape ⊖ δ``
    and ``φ_shell = max(φ, −φ_B)``, which is exact: inside the shell the nearest
    boundary is either the outer surface or ``∂B``; outside the shape the nearest
    shell point is on the outer surface; inside ``B`` the nearest one is on ``∂B``
    (``B ⊕ δ ⊆ shape``). Where both forms are exact they agree (tested). If the
    erosion is empty the shell is the whole shape.
    """

    def __init__(self, shape: Shape, delta: float, *, exact: bool = True) -> None:
        if not isinstance(shape, Shape):
            raise ValueError(f"shape must be a Shape, got {type(shape).__name__}")
        self.shape = shape
        self.delta = _positive(delta, "delta")
        self.exact = bool(exact)
        self.inner: Shape | None
        if self.exact and isinstance(shape, SolidShape):
            self.inner = shape.eroded(self.delta)
            self._formula = False
        else:
            self.inner = None
            self._formula = True

    def sdf(self, points: np.ndarray) -> np.ndarray:
        phi = self.shape.sdf(points)
        if self._formula:
            return np.maximum(phi, -phi - self.delta)
        if self.inner is None:
            return phi
        return np.maximum(phi, -self.inner.sdf(points))

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.shape.bounding_box()

    def volume(self) -> float:
        """Volume of the shell (``exact`` solid shells only)."""
        if self._formula or not isinstance(self.shape, SolidShape):
            raise ValueError("Shell.volume needs a SolidShape and exact=True")
        inner = 0.0 if self.inner is None else self.inner.volume()  # type: ignore[union-attr]
        return self.shape.volume() - inner

    def __repr__(self) -> str:
        return f"Shell({self.shape!r}, delta={self.delta:g}, exact={self.exact})"


class IsolatedParticles(Shape):
    """Union of disjoint spheres of ``radius`` around single particles (paper §3.4).

    The SDF ``min_k |x − c_k| − r`` is exact for disjoint spheres (outside, the distance
    to a union is the smallest distance; inside, the one sphere containing the point is
    the nearest boundary), so overlapping spheres are refused.

    Parameters
    ----------
    centers : (K, 3) float64, particle positions, K ≥ 1, pairwise ≥ 2·radius apart.
    radius : float, sphere radius (the paper uses Δx).
    """

    def __init__(self, centers: np.ndarray, radius: float) -> None:
        c = np.array(centers, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] == 0:
            raise ValueError(f"centers must have shape (K, 3) with K ≥ 1, got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise ValueError("centers must be finite")
        self.radius = _positive(radius, "radius")
        self._tree = cKDTree(c)
        if c.shape[0] > 1:
            d = self._tree.query(c, k=2)[0][:, 1]
            if d.min() < 2.0 * self.radius:
                raise ValueError(
                    f"spheres overlap: closest centres are {d.min():.6g} apart, less than 2·radius = {2 * self.radius:g}"
                )
        c.flags.writeable = False
        self.centers = c

    def sdf(self, points: np.ndarray) -> np.ndarray:
        d, _ = self._tree.query(_as_points(points), k=1)
        return d - self.radius

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.centers.min(axis=0) - self.radius, self.centers.max(axis=0) + self.radius

    def volume(self) -> float:
        return self.centers.shape[0] * 4.0 / 3.0 * math.pi * self.radius**3

    def __repr__(self) -> str:
        return f"IsolatedParticles({self.centers.shape[0]} centres, radius={self.radius:g})"


# --------------------------------------------------------------------------- random shapes


def _draw(rng: np.random.Generator, name: str, lo: float, hi: float) -> float:
    if lo == hi:
        return lo
    if name in _LINEAR_PARAMS:
        return float(rng.uniform(lo, hi))
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _merged_ranges(kind: str, ranges: Mapping[str, tuple[float, float]] | None) -> dict[str, tuple[float, float]]:
    out = dict(PARAM_RANGES[kind])
    for name, r in (ranges or {}).items():
        if name not in out:
            raise ValueError(f"unknown parameter {name!r} for {kind}; known: {sorted(out)}")
        lo, hi = (float(x) for x in r)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
            raise ValueError(f"range of {kind}.{name} must be finite with 0 ≤ lo ≤ hi, got {r!r}")
        if name not in _LINEAR_PARAMS and lo == 0.0:
            raise ValueError(f"range of {kind}.{name} must have lo > 0 (drawn log-uniformly), got {r!r}")
        out[name] = (lo, hi)
    return out


def random_shape(
    kind: str,
    rng: np.random.Generator,
    dx: float,
    extent: float | None = None,
    *,
    ranges: Mapping[str, tuple[float, float]] | None = None,
) -> SolidShape:
    """Draw one training shape of ``kind`` (one of :data:`SHAPE_KINDS`).

    Parameters
    ----------
    kind : "sphere" | "capped_cylinder" | "capped_cone" | "torus".
    rng : numpy Generator; the only source of randomness.
    dx : float, cell size Δx; every size is a multiple of it (see :data:`PARAM_RANGES`).
    extent : float or None, world size of the cube ``[0, extent)³`` holding the centre.
        The centre is a random cell of that cube plus a uniform sub-cell offset in
        ``[0, Δx)³``, so all phases of the surface against the grid are sampled. ``None``
        means one cell: features and targets are invariant under whole-cell
        translations (docs/method.md §2), so only the sub-cell offset matters, and small
        coordinates lose no float precision.
    ranges : optional overrides of :data:`PARAM_RANGES[kind]`, in multiples of Δx
        (``top_fraction`` is a fraction).

    Returns
    -------
    A :class:`Sphere`, :class:`CappedCylinder`, :class:`CappedCone` or :class:`Torus`
    with a uniformly random orientation (Haar measure on SO(3)).
    """
    if kind not in PARAM_RANGES:
        raise ValueError(f"unknown shape kind {kind!r}; expected one of {SHAPE_KINDS}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    dx = _positive(dx, "dx")
    cells = 1 if extent is None else max(1, int(math.floor(_positive(extent, "extent") / dx)))
    pr = _merged_ranges(kind, ranges)
    centre = (rng.integers(0, cells, size=3) + rng.random(3)) * dx
    if kind == "sphere":
        return Sphere(centre, _draw(rng, "radius", *pr["radius"]) * dx)
    rot = Rotation.random(rng=rng).as_matrix()
    if kind == "capped_cylinder":
        r = _draw(rng, "radius", *pr["radius"])
        h = _draw(rng, "half_height", *pr["half_height"])
        return CappedCylinder(centre, rot, r * dx, h * dx)
    if kind == "capped_cone":
        rb = _draw(rng, "r_bottom", *pr["r_bottom"])
        frac = _draw(rng, "top_fraction", *pr["top_fraction"])
        h = _draw(rng, "half_height", *pr["half_height"])
        return CappedCone(centre, rot, rb * dx, frac * rb * dx, h * dx)
    major = _draw(rng, "major", *pr["major"])
    lo, hi = pr["minor"]
    hi = min(hi, major - _TORUS_MIN_HOLE)
    if hi < lo:
        raise ValueError(
            f"torus major {major:g}Δx leaves no room for minor ≥ {lo:g}Δx and a hole ≥ {_TORUS_MIN_HOLE}Δx"
        )
    minor = _draw(rng, "minor", lo, hi)
    return Torus(centre, rot, major * dx, minor * dx)


def random_shell_delta(
    rng: np.random.Generator, dx: float, delta_range: tuple[float, float] = SHELL_DELTA_RANGE
) -> float:
    """Thin-sheet thickness δ, uniform in ``delta_range`` (multiples of Δx), in world units."""
    lo, hi = (float(x) for x in delta_range)
    if not (0.0 < lo <= hi and math.isfinite(hi)):
        raise ValueError(f"delta_range must satisfy 0 < lo ≤ hi, got {delta_range!r}")
    return float(rng.uniform(lo, hi)) * _positive(dx, "dx")
