"""Shared scenes, metrics, method runner and output helpers of the evaluation suite.

Conventions used by every experiment (paper §4, docs/method.md §10):

* ``h`` is the output spacing of φ, the same for every method; our CNN works on feature
  cells ``Δx = 2h`` (resolution doubling), the baselines directly at ``h``.
* Volume particles are Poisson-disk samples (``training.sampling.sample_particles``) at
  ``ppc`` particles per cell ``Δx³``; every method is told the nominal spacing
  ``Δp = (Δx³ / ppc)^⅓``.
* φ is compared through the distance estimate ``d = φ / ‖∇φ‖`` with a central
  difference of one cell ``h`` on the trilinear φ (``FluidSurface.sample``), so methods
  whose φ is not a distance (splashsurf's density minus a threshold) are comparable.
"""

from __future__ import annotations

import csv
import functools
import io as _io
import json
import math
import os
import platform
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import InputError, InputTypeError
from o3d_fluidsurf.formats.atomic import atomic_output, write_atomic
from o3d_fluidsurf.surface import FluidSurface
from training.shapes import Shape

__all__ = [
    "ROOT",
    "SIZES",
    "BumpySphere",
    "Experiment",
    "MethodRun",
    "blobby_sphere",
    "bumpy_sphere",
    "cached",
    "calibrate_offset",
    "check_size",
    "compose_panels",
    "distance_estimate",
    "enright_error",
    "experiment_main",
    "fibonacci_sphere",
    "finish_experiment",
    "inside_components",
    "jsonable",
    "largest_component",
    "machine_info",
    "mesh_topology",
    "method_units",
    "method_identity",
    "model_label",
    "register_models",
    "mesh_volume",
    "nominal_spacing",
    "panel_file",
    "png_size_ok",
    "print_progress",
    "ray_extent",
    "read_json",
    "render_panel",
    "run_method",
    "sample_volume",
    "save_figure",
    "select_methods",
    "set_single_thread",
    "smooth_fit_residual",
    "start_experiment",
    "unit",
    "write_csv",
    "write_json",
]

ROOT = Path(__file__).resolve().parents[2]
#: Names of the run sizes every experiment knows.
SIZES: tuple[str, ...] = ("tiny", "quick", "full")
#: Largest PNG the report commits (bytes).
PNG_LIMIT = 300_000
#: Per-point distance errors are capped at this many ``h`` (our band, 4Δx = 8h): a
#: point where a method has no surface nearby (φ clamped to its band, ‖∇φ‖ = 0) would
#: otherwise count as an infinite error.
DISTANCE_CAP_H = 8.0


# --------------------------------------------------------------------------- validation


def _positive(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputTypeError(f"{name} must be a number, got {type(value).__name__}")
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise InputError(f"{name} must be finite and > 0, got {value!r}")
    return v


def _points(points: Any, name: str = "points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{name} must have shape (M, 3), got {p.shape}")
    return p


def check_size(size: str) -> str:
    """Return ``size`` if it names a run size, else raise :class:`InputError`."""
    if size not in SIZES:
        raise InputError(f"size must be one of {SIZES}, got {size!r}")
    return size


# --------------------------------------------------------------------------- scenes


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly uniform unit vectors (Fibonacci lattice): ``(n, 3) float64``."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"n must be a positive integer, got {n!r}")
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    rho = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    lon = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.stack([rho * np.cos(lon), rho * np.sin(lon), z], axis=1)


# Bump patterns: polynomials P(u) of the unit direction u, mixtures of spherical
# harmonics of low degree (l = 2…4), normalised below so that max |Y| = 1.
def _pattern_bumpy(u: np.ndarray) -> np.ndarray:
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    # l = 3 (xyz and a sectoral x³ − 3xy²) and the cubic l = 4 harmonic.
    return x * y * z + 0.5 * (x**4 + y**4 + z**4 - 0.6) + 0.3 * (x**3 - 3.0 * x * y * y)


def _pattern_blobby(u: np.ndarray) -> np.ndarray:
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    # Broad lobes: l = 2 and l = 3 only.
    return (x * x - y * y) + 0.7 * y * z + 0.5 * (z**3 - 0.6 * z) + 0.4 * x * z


_PATTERNS: dict[str, Callable[[np.ndarray], np.ndarray]] = {"bumpy": _pattern_bumpy, "blobby": _pattern_blobby}
_PATTERN_MAX: dict[str, float] = {}


class BumpySphere(Shape):
    """Star-shaped body ``r(u) = R (1 + a · Y(u))`` around ``center`` (not a training shape).

    ``Y`` is one of the fixed low-degree harmonic patterns (``"bumpy"``: l = 3, 4;
    ``"blobby"``: l = 2, 3) scaled to ``max |Y| = 1`` (measured on 200 000 directions).

    The signed distance is the first-order estimate ``F / ‖∇F‖`` of
    ``F(x) = |x − c| − r((x − c)/|x − c|)``: exact on the surface and accurate to
    ``O(F² κ)`` near it, which is where it is used (the 0.25Δx sampling gap, the
    deviation of mesh vertices); no training shape needs it to be exact far away.
    """

    def __init__(self, center: Sequence[float], radius: float, amplitude: float, pattern: str = "bumpy") -> None:
        c = np.asarray(center, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise InputError(f"center must be a finite 3-vector, got {center!r}")
        self.center = c
        self.radius = _positive(radius, "radius")
        a = float(amplitude)
        if not 0.0 <= a < 0.5:
            raise InputError(f"amplitude must lie in [0, 0.5) (a fraction of the radius), got {amplitude!r}")
        self.amplitude = a
        if pattern not in _PATTERNS:
            raise InputError(f"pattern must be one of {tuple(_PATTERNS)}, got {pattern!r}")
        self.pattern = pattern
        if pattern not in _PATTERN_MAX:
            _PATTERN_MAX[pattern] = float(np.abs(_PATTERNS[pattern](fibonacci_sphere(200_000))).max())
        self._scale = 1.0 / _PATTERN_MAX[pattern]

    def y(self, directions: np.ndarray) -> np.ndarray:
        """Bump pattern ``Y(u)`` of unit ``directions`` (M, 3): ``(M,) float64`` in [−1, 1]."""
        return self._scale * _PATTERNS[self.pattern](_points(directions, "directions"))

    def surface_radius(self, directions: np.ndarray) -> np.ndarray:
        """``r(u)`` of unit ``directions`` (M, 3): ``(M,) float64``."""
        return self.radius * (1.0 + self.amplitude * self.y(directions))

    def _f(self, x: np.ndarray) -> np.ndarray:
        d = x - self.center
        rho = np.linalg.norm(d, axis=1)
        u = d / np.maximum(rho, 1e-300)[:, None]
        return rho - self.surface_radius(u)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        x = _points(points)
        f = self._f(x)
        eps = 1e-6 * self.radius
        grad = np.empty_like(x)
        for axis in range(3):
            e = np.zeros(3)
            e[axis] = eps
            grad[:, axis] = (self._f(x + e) - self._f(x - e)) / (2.0 * eps)
        return f / np.maximum(np.linalg.norm(grad, axis=1), 1e-12)

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        # max |Y| is measured on a finite set of directions: 2 % of the bump as margin.
        ext = self.radius * (1.0 + 1.02 * self.amplitude)
        return self.center - ext, self.center + ext

    def surface_points(self, n: int) -> np.ndarray:
        """``n`` points on the surface along Fibonacci directions: ``(n, 3) float64``."""
        u = fibonacci_sphere(n)
        return self.center + u * self.surface_radius(u)[:, None]

    def volume(self, n: int = 400_000) -> float:
        """``∫ r(u)³/3 dΩ`` by the mean over ``n`` Fibonacci directions (relative error ~1e-6)."""
        u = fibonacci_sphere(n)
        return float(4.0 * math.pi / 3.0 * np.mean(self.surface_radius(u) ** 3))

    def __repr__(self) -> str:
        return (
            f"BumpySphere(center={self.center.tolist()}, radius={self.radius:g}, "
            f"amplitude={self.amplitude:g}, pattern={self.pattern!r})"
        )


def bumpy_sphere(center: Sequence[float] = (0.35, 0.35, 0.35), radius: float = 0.15) -> BumpySphere:
    """The bumpy sphere of the Enright and rigid-motion tests: bumps of ±10 % of R (l = 3, 4)."""
    return BumpySphere(center, radius, 0.1, "bumpy")


def blobby_sphere(center: Sequence[float] = (0.5, 0.5, 0.5), radius: float = 0.15) -> BumpySphere:
    """The blobby sphere of the density sweep (paper Fig. 3): lobes of ±15 % of R (l = 2, 3)."""
    return BumpySphere(center, radius, 0.15, "blobby")


def nominal_spacing(dx: float, ppc: float) -> float:
    """Mean particle spacing ``Δp = (Δx³/ppc)^⅓`` of ``ppc`` particles per cell ``Δx³``."""
    return (_positive(dx, "dx") ** 3 / _positive(ppc, "ppc")) ** (1.0 / 3.0)


def sample_volume(shape: Shape, dx: float, ppc: float, seed: int) -> np.ndarray:
    """Volume particles of ``shape`` at ``ppc`` per cell ``Δx³`` (training's sampler, its 0.25Δx gap).

    Returns
    -------
    particles : (N, 3) float64, Poisson-disk samples, jittered, all with ``φ < −0.25Δx``.
    """
    from training.sampling import sample_particles

    return sample_particles(shape, dx, ppc, np.random.default_rng(seed), method="tiled")


# --------------------------------------------------------------------------- methods


def set_single_thread() -> None:
    """One thread for torch and numba from now on (the machine is shared).

    Only the runtime calls: numba refuses a changed ``NUMBA_NUM_THREADS`` once its
    pool has started, and BLAS reads ``OMP_NUM_THREADS`` only at import, so entry
    scripts (``pipelines/evaluation/report.py``) set those variables before importing anything.
    """
    import numba
    import torch

    torch.set_num_threads(1)
    numba.set_num_threads(1)


#: Methods that run ``ours`` with a chosen model (label → callable), added by
#: :func:`register_models`; ``select_methods`` finds them beside the baselines.
_MODEL_METHODS: dict[str, Callable[..., FluidSurface]] = {}
#: label → what the label stands for: the model as given and its file's sha256.
MODEL_SPECS: dict[str, dict[str, Any]] = {}
#: Prefix of the label of a model method: ``ours-v1``, ``ours-v2-reference``.
MODEL_PREFIX = "ours-"


def model_label(spec: str | os.PathLike[str]) -> str:
    """The method label of a model given by name or path: ``ours-<name>`` or ``ours-<file stem>``."""
    from o3d_fluidsurf.model import registry

    text = os.fspath(spec)
    name = text if registry.is_name(text) else Path(text).stem
    return MODEL_PREFIX + name


def register_models(specs: Iterable[str | os.PathLike[str]]) -> list[str]:
    """Make each model (a shipped name or a model file's path) a method ``ours-<name>``.

    The file is resolved and read here (an unknown name or a bad file fails now, with
    the registry's one-line error) and its sha256 becomes part of every cached unit's
    configuration (:func:`method_identity`), so changed weights under the same label
    are recomputed. Returns the labels in order.

    Raises
    ------
    InputError
        Two models would get the same label (two files with one stem).
    ModelError
        As :func:`o3d_fluidsurf.load_model`.
    """
    import hashlib

    from o3d_fluidsurf.model import registry
    from o3d_fluidsurf.model.checkpoints import load_model

    labels: list[str] = []
    for spec in specs:
        label = model_label(spec)
        path, shipped = registry.resolve(spec)
        load_model(spec, None)  # any head; validate now: corrupt or foreign files fail before any experiment
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        if label in labels or (label in MODEL_SPECS and MODEL_SPECS[label]["sha256"] != digest):
            raise InputError(f"two models would both be labelled {label!r}; rename one of the files")
        given = os.fspath(spec) if shipped is not None else os.path.abspath(path)
        MODEL_SPECS[label] = {
            "model": os.fspath(spec) if shipped is not None else os.path.relpath(path, ROOT),
            "member": None if shipped is None else shipped.name,
            "sha256": digest,
            "path": str(path),
        }
        _MODEL_METHODS[label] = _model_method(given, label)
        labels.append(label)
    return labels


def _model_method(model: str, label: str) -> Callable[..., FluidSurface]:
    def method(positions: np.ndarray, *, voxel_size: float, particle_spacing: float, **kwargs: Any) -> FluidSurface:
        from o3d_fluidsurf.baselines import ours

        return ours(positions, voxel_size=voxel_size, particle_spacing=particle_spacing, model=model, **kwargs)

    method.__doc__ = f"Our CNN with the model {model!r} (resolution doubling: feature cells ``Δx = 2h``)."
    method.__name__ = label
    return method


def method_identity(name: str) -> dict[str, Any]:
    """What a cached result of method ``name`` must also match: the model's sha256 for ours.

    ``ours`` is the default model (its file's hash, so that a new default is not read
    from caches made with the old one); ``ours-<model>`` its model's. Baselines: ``{}``.
    """
    if name in MODEL_SPECS:
        return {"model_sha256": MODEL_SPECS[name]["sha256"]}
    if name == "ours":
        import hashlib

        from o3d_fluidsurf.model.checkpoints import default_model_path

        path = default_model_path()
        if path.is_file():
            return {"model_sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    return {}


def select_methods(names: Iterable[str] | None = None) -> dict[str, Callable[..., FluidSurface]]:
    """The registered methods (``o3d_fluidsurf.baselines.METHODS``), optionally filtered.

    Parameters
    ----------
    names : iterable of str or None; None keeps every registered method. Unknown
        names raise :class:`InputError` listing the registered ones. Models made
        methods by :func:`register_models` (``ours-<name>``) are found too.
    """
    from o3d_fluidsurf.baselines import METHODS

    if names is None:
        return dict(METHODS)
    known = {**METHODS, **_MODEL_METHODS}
    wanted = list(names)
    unknown = [n for n in wanted if n not in known]
    if unknown:
        raise InputError(f"unknown methods {unknown}; registered: {sorted(known)}")
    return {n: known[n] for n in wanted}


@dataclass
class MethodRun:
    """One reconstruction: the surface (None on failure), wall time and error text."""

    surface: FluidSurface | None
    seconds: float
    error: str | None = None


def run_method(method: Callable[..., FluidSurface], positions: np.ndarray, h: float, spacing: float) -> MethodRun:
    """Call ``method(positions, voxel_size=h, particle_spacing=spacing)``, catching its failure.

    A baseline that fails on one scene (e.g. an empty result for isolated particles)
    is recorded as an error in the results instead of stopping the whole report.
    """
    t0 = time.perf_counter()
    try:
        surface = method(np.asarray(positions, dtype=np.float64), voxel_size=float(h), particle_spacing=float(spacing))
    except Exception as exc:  # noqa: BLE001 - every failure is reported, none is hidden
        last = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return MethodRun(None, time.perf_counter() - t0, last)
    if not isinstance(surface, FluidSurface):
        return MethodRun(None, time.perf_counter() - t0, f"returned {type(surface).__name__}, not a FluidSurface")
    return MethodRun(surface, time.perf_counter() - t0)


def print_progress(text: str, run: MethodRun) -> None:
    """Print one reconstruction's progress line: ``text``, the run's seconds, its error if it failed."""
    print(f"{text} ({run.seconds:.1f}s)" + (f" error: {run.error}" if run.error else ""), flush=True)


# --------------------------------------------------------------------------- metrics


def distance_estimate(surface: FluidSurface, points: np.ndarray, offset: float = 0.0) -> np.ndarray:
    """``(φ − offset) / ‖∇φ‖`` at ``points``, capped at ``DISTANCE_CAP_H · h`` in magnitude.

    ``∇φ`` is the central difference of the trilinear φ with step ``h`` (one grid cell)
    on each axis. Where ``‖∇φ‖`` vanishes (no surface within the method's band) the
    estimate is ``±cap`` with the sign of ``φ − offset``.

    Parameters
    ----------
    surface : FluidSurface, spacing ``h``.
    points : (M, 3) float64, world positions.
    offset : float, iso value subtracted from φ (world units of φ).

    Returns
    -------
    d : (M,) float64, world length units.
    """
    phi, g = _phi_and_gradient_norm(surface, points)
    phi = phi - float(offset)
    cap = DISTANCE_CAP_H * surface.voxel_size
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(g > 0.0, phi / g, np.sign(phi) * cap)
    return np.clip(d, -cap, cap)


def _phi_and_gradient_norm(surface: FluidSurface, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """φ and ``‖∇φ‖`` (central differences of one cell ``h`` on each axis) at ``points``."""
    x = _points(points)
    h = surface.voxel_size
    phi = surface.sample(x)
    grad = np.empty_like(x)
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = h
        grad[:, axis] = (surface.sample(x + e) - surface.sample(x - e)) / (2.0 * h)
    return phi, np.linalg.norm(grad, axis=1)


def _phi_and_weight(surface: FluidSurface, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """φ and ``1/‖∇φ‖`` (0 where the gradient vanishes) at ``points``."""
    phi, g = _phi_and_gradient_norm(surface, points)
    with np.errstate(divide="ignore"):
        w = np.where(g > 0.0, 1.0 / g, 0.0)
    return phi, w


def enright_error(surface: FluidSurface, markers: np.ndarray, offset: float = 0.0) -> float:
    """Enright error ``E = (1/N) Σ |φ(x_i) − c| / ‖∇φ(x_i)‖`` over the ``N`` markers (world units).

    Each term is capped at ``DISTANCE_CAP_H · h`` (see :func:`distance_estimate`).
    """
    return float(np.mean(np.abs(distance_estimate(surface, markers, offset))))


def calibrate_offset(surface: FluidSurface, markers: np.ndarray) -> float:
    """The iso offset ``c`` minimising ``Σ |φ(x_i) − c| / ‖∇φ(x_i)‖`` (docs/method.md §10 calibration).

    The sum is ``Σ w_i |φ_i − c|`` with ``w_i = 1/‖∇φ_i‖`` (the gradient does not depend
    on ``c``), minimised by the weighted median of the ``φ_i``. Markers with a vanishing
    gradient have weight 0 here; they cost the same capped amount at any ``c`` that
    stays within the band. Returns 0 when no marker has a gradient.

    Returns
    -------
    c : float, in φ's units.
    """
    phi, w = _phi_and_weight(surface, markers)
    if not np.any(w > 0.0):
        return 0.0
    order = np.argsort(phi)
    phi, w = phi[order], w[order]
    cw = np.cumsum(w)
    k = int(np.searchsorted(cw, 0.5 * cw[-1]))
    return float(phi[min(k, len(phi) - 1)])


def mesh_volume(mesh: Any) -> float:
    """Signed volume enclosed by a triangle mesh (divergence theorem; outward triangles > 0)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.triangles, dtype=np.int64)
    if len(f) == 0:
        return 0.0
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def largest_component(mesh: Any) -> tuple[Any, int]:
    """The largest connected piece of a triangle mesh (by triangles) and how many others there were.

    Spurious pieces — interior bubbles where a colour field dips below its iso value
    inside the fluid, specks around stray particles — are counted, not measured: a
    handful of vertices 20h deep would otherwise dominate any RMS of the outer surface.

    Returns
    -------
    (mesh, others) : an ``open3d.geometry.TriangleMesh`` (a copy) and the number of
    other connected pieces.
    """
    import copy

    tri = np.asarray(mesh.triangles)
    if len(tri) == 0:
        return mesh, 0
    labels, counts, _ = mesh.cluster_connected_triangles()
    labels, counts = np.asarray(labels), np.asarray(counts)
    keep = copy.deepcopy(mesh)
    keep.remove_triangles_by_mask(labels != int(np.argmax(counts)))
    keep.remove_unreferenced_vertices()
    return keep, int(len(counts) - 1)


def mesh_topology(mesh: Any) -> dict[str, int]:
    """Connected pieces and handles of a triangle mesh, by the Euler characteristic of each piece.

    A closed orientable piece of genus ``g`` has ``χ = V − E + F = 2 − 2g``; a hole
    punched through a sheet (or a tunnel) adds a handle. The pieces are those of
    ``cluster_connected_triangles``; ``V`` counts the vertices the piece's triangles use.

    Returns
    -------
    dict with ``pieces``; ``genus`` (sum over the pieces of ``(2 − χ)/2``, rounded, of the
    closed ones); ``genus_largest`` (of the piece with the most triangles);
    ``boundary_edges`` (edges of one triangle: 0 for a closed mesh; pieces with any are
    left out of the genus) and ``nonmanifold_edges`` (edges of more than two triangles).
    """
    tri = np.asarray(mesh.triangles, dtype=np.int64)
    if len(tri) == 0:
        return {"pieces": 0, "genus": 0, "genus_largest": 0, "boundary_edges": 0, "nonmanifold_edges": 0}
    labels = np.asarray(mesh.cluster_connected_triangles()[0], dtype=np.int64)
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    edge_label = np.concatenate([labels, labels, labels])
    uniq, inverse, count = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    pieces = int(labels.max()) + 1
    genus_total = 0
    genus_of = np.zeros(pieces, dtype=np.int64)
    boundary = int(np.sum(count == 1))
    for k in range(pieces):
        t = tri[labels == k]
        f = len(t)
        v = len(np.unique(t))
        ek = np.unique(inverse[edge_label == k])
        if np.any(count[ek] == 1):
            continue
        chi = v - len(ek) + f
        genus_of[k] = round((2 - chi) / 2)
        genus_total += int(genus_of[k])
    largest = int(np.argmax(np.bincount(labels, minlength=pieces)))
    return {
        "pieces": pieces,
        "genus": genus_total,
        "genus_largest": int(genus_of[largest]),
        "boundary_edges": boundary,
        "nonmanifold_edges": int(np.sum(count > 2)),
    }


def inside_components(surface: FluidSurface, max_points: int = 400**3) -> int:
    """Number of 6-connected components of the grid nodes with ``φ < 0``."""
    from scipy import ndimage

    if not np.any(surface.grid.data < 0.0):
        return 0
    _, _, values = surface.to_dense(max_points=max_points)
    _, n = ndimage.label(values < 0.0)
    return int(n)


def ray_extent(surface: FluidSurface, origins: np.ndarray, directions: np.ndarray, r_max: float) -> np.ndarray:
    """Distance along each ray from an inside origin to the first zero crossing of φ.

    φ is marched in steps of ``h/4`` up to ``r_max`` and the crossing is interpolated
    linearly between the two samples around it. Rays whose origin is not inside
    (φ ≥ 0) give 0; rays that stay inside up to ``r_max`` give ``r_max``.

    Parameters
    ----------
    origins, directions : (M, 3) float64; directions need not be normalised.
    r_max : float, world length.

    Returns
    -------
    extent : (M,) float64.
    """
    o = _points(origins, "origins")
    d = _points(directions, "directions")
    if d.shape != o.shape:
        raise InputError(f"directions must have the shape of origins {o.shape}, got {d.shape}")
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    step = surface.voxel_size / 4.0
    ts = np.arange(0.0, _positive(r_max, "r_max") + step, step)
    phi = np.stack([surface.sample(o + t * d) for t in ts], axis=1)  # (M, T)
    out = np.full(len(o), ts[-1])
    outside = phi >= 0.0
    first = np.argmax(outside, axis=1)
    has = outside.any(axis=1)
    out[has & (first == 0)] = 0.0
    k = has & (first > 0)
    i = np.flatnonzero(k)
    j = first[i]
    p0, p1 = phi[i, j - 1], phi[i, j]
    frac = p0 / np.where(p0 - p1 != 0.0, p0 - p1, 1.0)
    out[i] = ts[j - 1] + frac * step
    return out


def smooth_fit_residual(directions: np.ndarray, values: np.ndarray, degree: int = 6) -> np.ndarray:
    """Residual of a least-squares fit of ``values`` by polynomials of the unit direction.

    A polynomial of degree ``degree`` in ``(u_x, u_y, u_z)`` spans the spherical harmonics
    ``l ≤ degree`` on the sphere, so the residual is the part of ``values`` varying on
    scales shorter than about ``2πR/degree`` — the roughness, with offset, shrinkage and
    smoothed bumps (the "deviation") removed.

    Parameters
    ----------
    directions : (M, 3) float64, unit vectors.
    values : (M,) float64.

    Returns
    -------
    residual : (M,) float64.
    """
    u = _points(directions, "directions")
    y = np.asarray(values, dtype=np.float64).reshape(-1)
    if y.shape[0] != u.shape[0]:
        raise InputError(f"values must have one entry per direction ({u.shape[0]}), got {y.shape[0]}")
    cols = []
    for i in range(degree + 1):
        for j in range(degree + 1 - i):
            for k in range(degree + 1 - i - j):
                cols.append(u[:, 0] ** i * u[:, 1] ** j * u[:, 2] ** k)
    a = np.stack(cols, axis=1)
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return y - a @ coef


# --------------------------------------------------------------------------- outputs


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> Path:
    """Write ``rows`` (dicts with the same keys, in order) as CSV, atomically."""
    if not rows:
        raise InputError(f"no rows to write to {path}")
    fields = list(rows[0].keys())
    buf = _io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: _fmt(row.get(k)) for k in fields})
    text = buf.getvalue()
    return write_atomic(path, lambda tmp: Path(tmp).write_text(text))


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "" if v is None else v


def jsonable(v: Any) -> Any:
    """``v`` with numpy scalars and arrays as Python numbers and lists, NaN/inf as None (JSON null).

    Results pass through this before they are stored *and* when computed, so that a
    fresh result and one read back from the cache look the same to the report.
    """
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def write_json(path: Path, data: Mapping[str, Any]) -> Path:
    """Write ``data`` as indented JSON (NaN/inf as null), atomically."""
    text = json.dumps(jsonable(dict(data)), indent=1, ensure_ascii=False) + "\n"
    return write_atomic(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def read_json(path: Path) -> dict[str, Any]:
    """The JSON object stored at ``path``."""
    return json.loads(Path(path).read_text(encoding="utf-8"))


def _file_names(obj: Any) -> list[str]:
    """Every string in a result that names a picture or array file (``*.png``, ``*.npy``)."""
    if isinstance(obj, Mapping):
        return [n for v in obj.values() for n in _file_names(v)]
    if isinstance(obj, (list, tuple)):
        return [n for v in obj for n in _file_names(v)]
    return [obj] if isinstance(obj, str) and obj.endswith((".png", ".npy")) else []


def cached(path: Path, config: Mapping[str, Any], force: bool, files_dir: Path | None = None) -> dict[str, Any] | None:
    """The stored result at ``path`` if it was made with this ``config`` and not ``force``.

    With ``files_dir``, a result whose pictures or arrays (the ``*.png``/``*.npy`` names
    it holds) are not all in that folder counts as missing, so that composite figures
    are never drawn from absent panels.
    """
    if force or not Path(path).is_file():
        return None
    try:
        data = read_json(path)
    except (OSError, ValueError):
        return None
    if data.get("config") != jsonable(dict(config)):
        return None
    if files_dir is not None and not all((Path(files_dir) / n).is_file() for n in _file_names(data)):
        return None
    return data


def unit(
    path: Path,
    config: Mapping[str, Any],
    force: bool,
    compute: Callable[[], dict[str, Any]],
    files_dir: Path | None = None,
) -> dict[str, Any]:
    """The cached result of one (experiment, method) unit at ``path``, or ``compute()`` it and store it.

    The stored JSON carries ``config``; a file made with another configuration (another
    size, other parameters, another method) is recomputed, so a resumed run never mixes
    sizes. Failures of a method are stored too (as ``"error"`` entries): they are
    results; ``force`` retries them. ``files_dir``: see
    :func:`cached`.
    """
    hit = cached(path, config, force, files_dir)
    if hit is not None:
        return hit
    result = dict(compute())
    result["config"] = jsonable(dict(config))
    write_json(path, result)
    return jsonable(result)


def machine_info() -> dict[str, Any]:
    """CPU model and count, platform, date: what the report states about where it ran."""
    cpu = platform.processor() or "unknown"
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "cpu family", "model") and key not in fields:
                fields[key] = value.strip()
            if not line.strip() and fields:
                break
    except OSError:
        pass
    if "model name" in fields:
        cpu = fields["model name"]
        # a bare "AMD EPYC" names no generation: the family and model numbers do (25/1: Zen 3)
        if "cpu family" in fields and "model" in fields:
            cpu += f" (family {fields['cpu family']} model {fields['model']})"
    import torch

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "date": time.strftime("%Y-%m-%d %H:%M %Z"),
    }


def _shrink_png(path: Path) -> None:
    """Re-encode ``path`` until it is under :data:`PNG_LIMIT`: fewer colours, then smaller.

    Shaded mesh pictures have a gradient on every facet, so a palette alone is not
    always enough; each further try scales the picture by 0.85.
    """
    if path.stat().st_size <= PNG_LIMIT:
        return
    from PIL import Image

    with Image.open(path) as im:
        rgb = im.convert("RGB")
    tries = [(256, 1.0), (128, 1.0), (64, 1.0)] + [(64, 0.85**k) for k in range(1, 8)]
    for colours, scale in tries:
        img = rgb if scale == 1.0 else rgb.resize((int(rgb.width * scale), int(rgb.height * scale)), Image.LANCZOS)
        img = img.quantize(colors=colours, method=Image.Quantize.MEDIANCUT)
        buf = _io.BytesIO()
        img.save(buf, format="PNG", optimize=True)
        if buf.tell() <= PNG_LIMIT:
            break
    data = buf.getvalue()
    write_atomic(path, lambda tmp: Path(tmp).write_bytes(data))


def png_size_ok(path: Path) -> bool:
    return Path(path).stat().st_size <= PNG_LIMIT


def save_figure(fig: Any, path: Path, dpi: int = 100, tight: bool = False) -> Path:
    """Save a matplotlib figure as PNG atomically, close it, keep it under the size limit.

    ``tight``: lay the figure out with ``fig.tight_layout()`` first.
    """
    import matplotlib.pyplot as plt

    if tight:
        fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_output(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    _shrink_png(path)
    return path


def panel_file(out: Path, name: str | None) -> Path | None:
    """The picture ``out/panels/<name>`` a unit made, or None where it made none (``name`` empty)."""
    return Path(out) / "panels" / name if name else None


def render_panel(
    mesh: Any,
    path: Path,
    *,
    view: tuple[float, float] = (25.0, -60.0),
    up: str = "z",
    panel_px: int = 330,
    max_triangles: int = 60_000,
) -> Path | None:
    """One mesh picture (``o3d_fluidsurf.ops.render``) at ``path``; None (and no file) for no mesh."""
    from o3d_fluidsurf.formats.images import render_mesh_png

    path = Path(path)
    if mesh is None or len(mesh.triangles) == 0:
        path.unlink(missing_ok=True)
        return None
    return render_mesh_png(mesh, path, view=view, up=up, size_px=panel_px, max_triangles=max_triangles)


def compose_panels(
    rows: Sequence[Sequence[tuple[str, Path | None]]],
    path: Path,
    *,
    title: str | None = None,
    row_labels: Sequence[str] | None = None,
    panel_px: int = 330,
) -> Path:
    """Put panel pictures in a grid, each titled; missing panels say "no surface".

    Parameters
    ----------
    rows : one sequence per row of ``(label, picture path or None)``.
    row_labels : optional text at the left of each row.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows or not all(rows):
        raise InputError("compose_panels needs at least one non-empty row")
    ncol = max(len(r) for r in rows)
    nrow = len(rows)
    left_in = 0.32 if row_labels else 0.0
    width_in = panel_px * ncol / 100 + left_in
    height_in = (panel_px / 100 + 0.3) * nrow + (0.35 if title else 0.0) + 0.2
    fig, axes = plt.subplots(nrow, ncol, figsize=(width_in, height_in), squeeze=False)
    for r, row in enumerate(rows):
        for c in range(ncol):
            ax = axes[r, c]
            ax.set_axis_off()
            if c >= len(row):
                continue
            label, img = row[c]
            ax.set_title(label, fontsize=9)
            if img is None or not Path(img).is_file():
                ax.text(0.5, 0.5, "no surface", ha="center", va="center", transform=ax.transAxes)
            else:
                ax.imshow(plt.imread(img))
    if title:
        fig.suptitle(title, fontsize=11, y=1 - 0.08 / height_in, va="top")
    fig.subplots_adjust(
        left=left_in / width_in,
        right=1,
        bottom=0,
        top=1 - (0.55 if title else 0.25) / height_in,
        wspace=0.02,
        hspace=0.12,
    )
    if row_labels is not None:
        for r, text in enumerate(row_labels):
            box = axes[r, 0].get_position()
            fig.text(
                0.5 * left_in / width_in,
                0.5 * (box.y0 + box.y1),
                text,
                rotation=90,
                ha="center",
                va="center",
                fontsize=9,
            )
    return save_figure(fig, path, dpi=100)


def experiment_main(run: Any, doc: str | None, argv: list[str] | None = None) -> tuple[int, dict]:
    """The command line every experiment module shares: ``--size --out --methods --force``.

    Returns the exit status and what ``run(out, size, methods, force)`` returned.
    """
    import argparse

    ap = argparse.ArgumentParser(description=(doc or "").splitlines()[0] if doc else None)
    ap.add_argument("--size", choices=SIZES, default="quick")
    ap.add_argument("--out", type=Path, default=Path("out/eval"))
    ap.add_argument("--methods", type=lambda s: [m for m in s.split(",") if m], default=None)
    ap.add_argument("--force", action="store_true")
    a = ap.parse_args(argv)
    set_single_thread()
    return 0, run(a.out, a.size, a.methods, a.force)


@dataclass(frozen=True)
class Experiment:
    """What one experiment's ``run`` works with: its size's configuration, the methods, its folder."""

    cfg: dict[str, Any]
    methods: dict[str, Callable[..., FluidSurface]]
    out: Path
    size: str
    force: bool


def start_experiment(
    configs: Mapping[str, dict[str, Any]],
    out_dir: Path,
    folder: str,
    size: str,
    methods: Sequence[str] | None,
    force: bool,
) -> Experiment:
    """The start of every experiment's ``run``: ``configs[size]``, the selected methods and
    the folder ``out_dir/folder`` with its ``panels/`` made."""
    cfg = configs[check_size(size)]
    selected = select_methods(methods)
    out = Path(out_dir) / folder
    (out / "panels").mkdir(parents=True, exist_ok=True)
    return Experiment(cfg, selected, out, size, force)


def method_units(
    exp: Experiment,
    compute: Callable[[str, Callable[..., FluidSurface], dict[str, Any], Path], dict[str, Any]],
    extra: Mapping[str, Any],
    prefix: str = "",
) -> dict[str, dict[str, Any]]:
    """``{method: unit result}`` of every selected method (:func:`unit`, stored at ``<prefix><method>.json``).

    The unit's configuration is ``{**exp.cfg, **extra, "method": name}`` plus
    :func:`method_identity`; ``compute(name, method, exp.cfg, exp.out)`` makes a missing one.
    """
    return {
        name: unit(
            exp.out / f"{prefix}{name}.json",
            {**exp.cfg, **extra, "method": name, **method_identity(name)},
            exp.force,
            functools.partial(compute, name, fn, exp.cfg, exp.out),
            exp.out / "panels",
        )
        for name, fn in exp.methods.items()
    }


def finish_experiment(exp: Experiment, key: str, results: dict[str, Any]) -> dict[str, Any]:
    """The end of every experiment's ``run``: its summary ``{"config", "size", key: results}``,
    written to ``summary.json`` and returned."""
    summary = {"config": exp.cfg, "size": exp.size, key: results}
    write_json(exp.out / "summary.json", summary)
    return summary
