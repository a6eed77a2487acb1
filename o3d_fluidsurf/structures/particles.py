"""Particles: validated positions, voxel-size checks, the grid origin, and one frame's ParticleData."""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import FluidSurfError, InputError, InputTypeError
from o3d_fluidsurf.params import check_aabb
from o3d_fluidsurf.structures.blocks import column_min


def check_xyz_array(
    arr: np.ndarray, name: str, *, errors: tuple[type[Exception], type[Exception]] = (InputTypeError, InputError)
) -> None:
    """Refuse anything but a non-empty ``(N, 3)`` array of real numbers (integers allowed).

    arr : the array to check; name : what the message calls it; errors : the exception
    classes for a wrong dtype and for a wrong shape or no particle.
    """
    type_error, value_error = errors
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise type_error(f"{name} must hold real numbers, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise value_error(f"{name} must have shape (N, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise value_error(f"{name} is empty: at least one particle is needed")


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
    check_xyz_array(arr, name)
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise InputError(
            f"{name} holds {int((~finite).sum())} non-finite position(s) (NaN or inf), the first at index {bad}; "
            "to drop such particles give a particle domain (--particle-aabb-min/--particle-aabb-max, or "
            "ReconstructionParams(particle_aabb=(lower, upper)))"
        )
    return arr.copy() if arr is points else arr


def _to_array(points: Any, name: str) -> np.ndarray:
    # An Open3D cloud exists only once open3d is imported: a caller passing numpy arrays
    # (the CLI, file readers) does not pay open3d's ~1 s import here.
    o3d = sys.modules.get("open3d")
    if o3d is not None and hasattr(o3d, "geometry"):
        if isinstance(points, o3d.geometry.PointCloud):
            return np.asarray(points.points)
        if isinstance(points, o3d.t.geometry.PointCloud):
            if "positions" not in points.point:
                raise InputError(f"{name} (open3d.t PointCloud) has no 'positions' attribute")
            return points.point.positions.cpu().numpy()
    if isinstance(points, (str, bytes)) or points is None:
        raise InputTypeError(f"{name} must be an open3d PointCloud or an (N, 3) array, got {type(points).__name__}")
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


#: Groups of names that mean the same attribute (compared case-insensitively); the
#: first of each group is the canonical name. ``P``/``p`` is deliberately absent:
#: Houdini's ``P`` is the position.
ATTRIBUTE_ALIASES: tuple[tuple[str, ...], ...] = (
    ("velocity", "velocities", "vel", "v"),
    ("density", "densities", "rho", "dens"),
    ("id", "ids", "particle_id", "pid", "index"),
    ("pressure", "pres"),
    ("mass", "masses", "m"),
    ("radius", "pscale"),
    ("normals", "normal", "n"),
    ("colors", "color", "colours", "colour", "cd"),
    ("temperature", "temp"),
    ("vorticity", "vort"),
)


def _alias_group(name: str) -> tuple[str, ...]:
    low = name.lower()
    for group in ATTRIBUTE_ALIASES:
        if low in group:
            return group
    return (low,)


def resolve_attribute(name: str, available: Iterable[str], *, where: str = "the particle data") -> str:
    """The name in ``available`` that ``name`` refers to.

    Tried in order: the exact name, the name ignoring case, then any alias of it from
    :data:`ATTRIBUTE_ALIASES` (ignoring case): ``"vel"``, ``"v"``, ``"Velocity"`` all
    find ``"velocity"``.

    Raises
    ------
    InputError
        No or several attributes match; the message names ``where`` and lists the
        available attributes.
    InputTypeError
        ``name`` is not a str.
    """
    if not isinstance(name, str):
        raise InputTypeError(f"attribute name must be a str, got {type(name).__name__}")
    names = list(available)
    if name in names:
        return name
    shown = ", ".join(names) if names else "none"
    for candidates in (
        [n for n in names if n.lower() == name.lower()],
        [n for n in names if n.lower() in _alias_group(name)],
    ):
        if len(candidates) == 1:
            return candidates[0]
        if len(candidates) > 1:
            raise InputError(f"{where}: attribute {name!r} is ambiguous: it matches {', '.join(candidates)}")
    group = _alias_group(name)
    tried = f" (or its aliases {', '.join(a for a in group if a != name.lower())})" if len(group) > 1 else ""
    raise InputError(f"{where}: no particle attribute {name!r}{tried}; available: {shown}")


@dataclass(frozen=True, eq=False)
class ParticleData:
    """One frame's particles: positions and per-particle attributes (read-only arrays).

    Attributes
    ----------
    positions : (N, 3) float64, C-contiguous, finite.
    attributes : mapping name → array, each ``(N,)`` (a scalar per particle) or
        ``(N, k)`` (a k-vector per particle, e.g. velocity ``(N, 3)``), in the units of
        the file. Floating-point attributes are float64, integer ones int64 (uint64
        where values exceed int64), booleans bool, strings str (``<U``); ``(N, 1)``
        columns are stored as ``(N,)``. Names are kept as the file spells them; look
        one up with :meth:`attribute`, which also understands the aliases of
        :data:`o3d_fluidsurf.structures.particles.ATTRIBUTE_ALIASES` (``"vel"`` finds
        ``"velocity"``).
    source : Path or None, the file read (None for data built in memory).
    dropped : int, particles the reader left out (outside its ``aabb``); 0 otherwise.

    Raises
    ------
    InputError, InputTypeError
        Positions not ``(N, 3)`` finite numbers, an attribute not of length N, an
        empty or non-str name, an object or complex array.
    """

    positions: np.ndarray
    attributes: Mapping[str, np.ndarray]
    source: Path | None = None
    dropped: int = 0

    def __post_init__(self) -> None:
        original = self.positions
        pos = as_positions(original, name="positions")
        if isinstance(original, np.ndarray) and np.shares_memory(pos, original):
            pos = pos.copy()  # made read-only below: never the caller's array
        pos.setflags(write=False)
        n = pos.shape[0]
        if not isinstance(self.attributes, Mapping):
            raise InputTypeError(f"attributes must be a mapping name → array, got {type(self.attributes).__name__}")
        attrs: dict[str, np.ndarray] = {}
        for name, value in self.attributes.items():
            if not isinstance(name, str) or not name:
                raise InputError(f"attribute names must be non-empty str, got {name!r}")
            attrs[name] = normalise_attribute(value, n, f"attribute {name!r}", InputError)
        source = None if self.source is None else Path(self.source)
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "attributes", MappingProxyType(attrs))
        object.__setattr__(self, "source", source)

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    @property
    def names(self) -> tuple[str, ...]:
        """The attribute names, in file order."""
        return tuple(self.attributes)

    def attribute(self, name: str) -> np.ndarray:
        """The attribute called ``name`` or one of its aliases (see :func:`o3d_fluidsurf.structures.particles.resolve_attribute`)."""

        return self.attributes[resolve_attribute(name, self.attributes, where=self._where())]

    def subset(self, index: Any) -> "ParticleData":
        """The particles selected by ``index`` (boolean mask ``(N,)`` or integer indices), with their attributes."""
        idx = np.asarray(index)
        if idx.dtype == bool:
            if idx.shape != (len(self),):
                raise InputError(f"a boolean index must have shape ({len(self)},), got {idx.shape}")
        elif not np.issubdtype(idx.dtype, np.integer):
            raise InputTypeError(f"index must be a boolean mask or integer indices, got dtype {idx.dtype}")
        return ParticleData(self.positions[idx], {k: v[idx] for k, v in self.attributes.items()}, self.source)

    def to_point_cloud(self) -> Any:
        """The positions as an ``open3d.geometry.PointCloud`` (attributes are not carried)."""
        import open3d as o3d

        # Vector3dVector refuses read-only arrays; it copies anyway.
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(self.positions)))

    def _where(self) -> str:
        return str(self.source) if self.source is not None else "the particle data"

    def __repr__(self) -> str:
        shown = ", ".join(f"{k}{list(v.shape[1:]) or ''}:{v.dtype}" for k, v in self.attributes.items())
        return f"ParticleData({len(self):,} particles, attributes=[{shown}], source={self.source})"


def normalise_attribute(value: Any, n: int, what: str, error: type[FluidSurfError]) -> np.ndarray:
    """``value`` as a read-only ``(n,)`` or ``(n, k)`` array of a canonical dtype (see :class:`ParticleData`)."""
    arr = np.asarray(value)
    if arr.ndim == 0 or arr.shape[0] != n:
        got = "a scalar" if arr.ndim == 0 else f"{arr.shape[0]:,} values"
        raise error(f"{what} has {got} for {n:,} particles")
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    elif arr.ndim > 2:
        arr = arr.reshape(n, -1)
    if arr.ndim == 2 and arr.shape[1] == 0:
        raise error(f"{what} has no components (shape {arr.shape})")
    kind = arr.dtype.kind
    if kind == "f":
        out = arr.astype(np.float64)
    elif kind == "i" or (kind == "u" and arr.dtype.itemsize < 8):
        out = arr.astype(np.int64)
    elif kind == "u":
        out = (
            arr.astype(np.int64) if arr.size == 0 or int(arr.max()) <= np.iinfo(np.int64).max else arr.astype(np.uint64)
        )
    elif kind == "b":
        out = arr.astype(bool)
    elif kind in "US":
        out = arr.astype(str)
    else:
        raise error(f"{what} has unsupported dtype {arr.dtype} (need numbers, booleans or strings)")
    out = np.ascontiguousarray(out)
    if np.shares_memory(out, arr) and out.flags.writeable:
        out = out.copy()  # never freeze the caller's array
    out.setflags(write=False)
    return out


def crop_to_aabb(points: Any, lower: Any, upper: Any, *, name: str = "points") -> tuple[np.ndarray, int]:
    """The particles inside the box ``[lower, upper]`` (boundary included), and how many were dropped.

    Non-finite particles (NaN or inf in any coordinate) lie outside every box and are
    dropped too, so a frame with a few blown-up particles still reconstructs.

    Parameters
    ----------
    points : what :func:`as_positions` takes, ``(N, 3)``.
    lower, upper : three finite numbers each, world units, ``lower < upper`` on every
        axis (see :func:`o3d_fluidsurf.params.check_aabb`).

    Returns
    -------
    kept : (M, 3) float64, the particles inside, in their original order (a copy).
    dropped : int, ``N - M``.

    Raises
    ------
    InputError
        An inverted, degenerate or non-finite box; points not ``(N, 3)``; no particle
        inside the box.
    InputTypeError
        Points or corners that are not numbers.
    """
    lo, hi = check_aabb(lower, upper, name="particle_aabb")
    arr = _to_array(points, name)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise InputTypeError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name} must have shape (N, 3), got {arr.shape}")
    arr = np.asarray(arr, dtype=np.float64)
    with np.errstate(invalid="ignore"):  # NaN compares False: dropped
        inside = ((arr >= np.asarray(lo)) & (arr <= np.asarray(hi))).all(axis=1)
    kept = int(inside.sum())
    if kept == 0:
        raise InputError(
            f"particle_aabb {lo} – {hi} leaves no particle: all {arr.shape[0]:,} particles lie outside it "
            "(or are not finite); check the box's corners and units"
        )
    out = np.ascontiguousarray(arr[inside], dtype=np.float64)
    return out, int(arr.shape[0] - kept)
