"""Particles filling analytic bodies, as in paper §3.4 (docs/method.md §9).

Pipeline of :func:`sample_particles`:

1. Poisson-disk samples (Bridson's algorithm, :func:`poisson_disk`) at the separation
   ``r`` that gives the requested particles per cell (:func:`separation_for_ppc`,
   calibrated by :func:`calibrate_separation`), grown over the body's bounding box
   enlarged by a margin, and only where the body's SDF is below that margin.
2. Jitter: every point moves by a uniform random displacement in a ball of radius
   ``JITTER_FRACTION · r``.
3. Cut: keep the points with ``φ < −gap`` (``gap = 0.25 Δx``, so the outermost particles
   sit at least 0.25Δx inside the analytic surface) that lie in the body's bounding box
   (the box walls bound the fluid of :class:`~training.shapes.Inverted`).

Jitter-then-cut rather than cut-then-jitter: both keep every particle at ``φ < −gap``,
but re-drawing the jitter of the particles that would leave (``jitter_mode="resample"``)
lets particles near the boundary move only inwards while nothing moves in from outside:
measured on a slab at 2 ppc (8 seeds, ~9 K particles in the outer layers), the density
within 0.1r of the cut is 0.86 of the interior's and 1.04 just behind it (0.1–0.25r),
against 0.98 and 1.00 (within counting noise) for the default ``"cut"``. Jittering
the whole Poisson set first and cutting afterwards keeps the density uniform up to the
cut, and the margin in step 1 keeps Bridson's own boundary layer (denser, within ~2r
of the growth domain's edge) away from the cut.

``method="tiled"`` replaces step 1 by copies of a cached periodic Poisson-disk tile
(:func:`periodic_tile`), ~6× (small bodies) to ~75× (inverted boxes) cheaper.

Everything random comes from a ``numpy.random.Generator`` argument; a given seed gives
identical particles.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ._pkg import KERNEL_RADIUS
from .shapes import IsolatedParticles, Shape

__all__ = [
    "PD_DENSITY",
    "PD_NCANDIDATES",
    "GAP_CELLS",
    "JITTER_FRACTION",
    "ISOLATED_EXTENT_CELLS",
    "TILE_SEPARATIONS",
    "TILE_COUNT",
    "poisson_disk",
    "periodic_tile",
    "separation_for_ppc",
    "sample_particles",
    "sample_isolated",
    "Calibration",
    "calibrate_separation",
    "benchmark_poisson",
]

#: Candidates per processed point in Bridson's algorithm (his suggested k = 30).
PD_NCANDIDATES = 30

#: Number density of :func:`poisson_disk` sets deep inside the domain, in points per
#: separation³: ``n = PD_DENSITY / r³``, so ``ppc = PD_DENSITY · (Δx / r)³``.
#: Measured by :func:`calibrate_separation` (``python -m training.sampling calibrate``):
#: the separations of 8, 4, 2, 1 and 0.5 ppc × 4 seeds, cubes of 40 separations,
#: counting the points farther than 3r from the walls: c = 0.5652 ± 0.0002 (standard
#: error of the 20 measurements, per separation 0.5645–0.5659); the free fit of
#: n ∝ r^−p gave p = 3.0000. The algorithm is scale-invariant, so one constant serves
#: every separation; a periodic tile (no walls at all) has 0.5648.
PD_DENSITY = 0.5652

#: Gap between the outermost particles and the analytic zero level set (paper §3.4), Δx.
GAP_CELLS = 0.25

#: Jitter amplitude as a fraction of the Poisson-disk separation r: displacements are
#: uniform in a ball of radius 0.25r. Poisson-disk sets keep a hard minimum distance r
#: that no simulation keeps; the jitter softens it to 0.5r. Much more (≥ 0.5r) would
#: let particles coincide and clump — SPH pressure and FLIP reseeding both prevent
#: clumps — and would wash out the sampling's uniformity, which is what lets the
#: features see a boundary at all; much less leaves the blue-noise signature intact.
JITTER_FRACTION = 0.25

#: Edge of the periodic Poisson-disk tiles of ``method="tiled"``, in separations. A
#: training sample's receptive field is its 10³ block plus the kernel radius on each
#: side, 16Δx, i.e. 39r at 8 ppc (r = 0.41Δx) and 24r at 2 ppc: no sample sees a
#: repetition of the tile.
TILE_SEPARATIONS = 48.0
#: Number of distinct tiles; each body uses one, rotated and shifted at random.
TILE_COUNT = 4
_TILE_SEED = 0x5EED
_TILES: dict[tuple[int, float], np.ndarray] = {}

#: Default edge of the cube holding isolated particles, Δx: about one feature window
#: plus a kernel radius, so neighbouring isolated particles often share a window.
ISOLATED_EXTENT_CELLS = 12.0

# Bridson's boundary effect (denser packing against the growth domain's edge) reaches
# ~2r; the growth margin keeps it that far, plus the jitter, from any kept particle.
_MARGIN_SEPARATIONS = 3.0
# Dart-throwing rounds used to find a seed inside the growth region.
_SEED_DRAWS, _SEED_ROUNDS = 512, 64


# --------------------------------------------------------------------------- validation


def _check_rng(rng: np.random.Generator) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def _positive(value: float, name: str) -> float:
    v = float(value)
    if not (v > 0.0 and math.isfinite(v)):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


# --------------------------------------------------------------------------- Poisson disk


def _independent_set(n: int, pairs: np.ndarray, priority: np.ndarray) -> np.ndarray:
    """Greedy maximal independent set in ``priority`` order (highest first), vectorised.

    Repeatedly accepts every live node whose priority beats all its live neighbours and
    removes the neighbours of accepted nodes; this yields exactly the sequential greedy
    set in priority order, in O(log n) rounds on random priorities.

    Parameters
    ----------
    n : number of nodes; pairs : (P, 2) int64 conflicting node pairs;
    priority : (n,) int64, distinct.

    Returns
    -------
    accepted : (n,) bool.
    """
    accepted = np.zeros(n, dtype=bool)
    if pairs.shape[0] == 0:
        accepted[:] = True
        return accepted
    alive = np.ones(n, dtype=bool)
    i, j = pairs[:, 0], pairs[:, 1]
    while alive.any():
        best = np.full(n, -1, dtype=np.int64)
        live = alive[i] & alive[j]
        np.maximum.at(best, i[live], priority[j[live]])
        np.maximum.at(best, j[live], priority[i[live]])
        win = alive & (priority > best)
        accepted |= win
        alive &= ~win
        lost = np.zeros(n, dtype=bool)
        lost[j[win[i]]] = True
        lost[i[win[j]]] = True
        alive &= ~lost
    return accepted


def poisson_disk(
    lo: np.ndarray,
    hi: np.ndarray,
    separation: float,
    rng: np.random.Generator,
    *,
    inside: Callable[[np.ndarray], np.ndarray] | None = None,
    ncandidates: int = PD_NCANDIDATES,
) -> np.ndarray:
    """Poisson-disk samples in the box ``[lo, hi)`` (Bridson 2007), vectorised by fronts.

    Bridson's algorithm grows the set from one seed: each point, once, proposes
    ``ncandidates`` candidates uniform in the spherical shell ``[r, 2r]`` around it and
    the candidates at least ``r`` from every point are accepted. Here all points of the
    current front are processed at once: candidates are checked against the accepted
    set with a KD-tree, and conflicts among the front's own candidates are resolved by
    a greedy independent set in random order (as if the candidates had been tried one
    after another in that order). Every pair of points is at least ``separation`` apart
    and the set is maximal up to Bridson's usual k-candidate approximation.
    Each point proposes candidates once, as in scipy's ``qmc.PoissonDisk``; Bridson's
    original keeps a point active until k tries in a row fail, which packs a few per
    cent denser. Either way the density is calibrated (:data:`PD_DENSITY`).

    Timing, ~50 K points in a cube of side 44.6r (``python -m training.sampling
    benchmark``, one run, 2 CPU cores shared with other jobs, load average ~5):
    scipy 1.17 ``qmc.PoissonDisk(3, radius=1, l_bounds, u_bounds).fill_space()``
    50 486 points in 60.2 s (1.19 ms per point: one Python-level step per candidate);
    this function 51 381 points in 3.0 s (58 µs per point), 20× faster. (An earlier run
    on a quieter machine: scipy 58.5 s for 48 575 points in a 44r cube, ours 2.3 s.)
    Densities deep inside: 0.556 points per r³ for scipy (its candidates are uniform in
    the whole ball of radius 2r, so 1/8 of them are wasted) and 0.565 here.

    Parameters
    ----------
    lo, hi : (3,) float64, box corners (world units).
    separation : float, minimum distance r between points.
    rng : numpy Generator.
    inside : optional ``(M, 3) float64 → (M,) bool`` restricting the growth region
        within the box (e.g. near a body). The region must be connected at the scale
        of r (growth starts from one seed), and is found by dart throwing: if none of
        ``512 × 64`` uniform draws lands in it, the result is empty.
    ncandidates : candidates per point (k).

    Returns
    -------
    points : (N, 3) float64, in the region, pairwise ≥ ``separation`` apart.
    """
    rng = _check_rng(rng)
    lo = np.asarray(lo, dtype=np.float64).reshape(-1)
    hi = np.asarray(hi, dtype=np.float64).reshape(-1)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError(f"lo and hi must be 3-vectors, got shapes {lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise ValueError(f"need finite lo < hi on every axis, got lo={lo.tolist()}, hi={hi.tolist()}")
    r = _positive(separation, "separation")
    k = int(ncandidates)
    if k < 1:
        raise ValueError(f"ncandidates must be ≥ 1, got {ncandidates!r}")

    def in_region(x: np.ndarray) -> np.ndarray:
        ok = np.all((x >= lo) & (x < hi), axis=1)
        if inside is not None and ok.any():
            ok[ok] = np.asarray(inside(x[ok]), dtype=bool)
        return ok

    seed = None
    for _ in range(_SEED_ROUNDS):
        x = rng.uniform(lo, hi, (_SEED_DRAWS, 3))
        hit = np.flatnonzero(in_region(x))
        if hit.size:
            seed = x[hit[0]]
            break
    if seed is None:
        return np.empty((0, 3), dtype=np.float64)
    return _grow(seed, r, rng, k, in_region, None)


def _grow(
    seed: np.ndarray,
    r: float,
    rng: np.random.Generator,
    k: int,
    in_region: Callable[[np.ndarray], np.ndarray] | None,
    period: float | None,
) -> np.ndarray:
    """Bridson's front growth from ``seed`` (3,); ``period`` makes the cube ``[0, period)³`` periodic."""
    chunks = [seed[None, :]]
    front = seed[None, :]

    def tree_of(x: np.ndarray) -> cKDTree:
        return cKDTree(x, boxsize=period)

    # Accepted points live in a few KD-trees of geometrically decreasing size (the
    # "logarithmic method"): adding a front builds one small tree and merges trees of
    # similar size, so each point is rebuilt O(log N) times rather than once per front
    # (≈3× less tree building on 150 K points). Candidates are checked newest tree
    # first: they are born within 2r of the newest points, so most conflicts are found
    # there and only ~10 % of the candidates reach the big trees.
    trees = [tree_of(front)]
    while front.shape[0]:
        b = front.shape[0]
        direction = rng.standard_normal((b, k, 3))
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
        # Uniform in the shell's volume: radius³ uniform in [r³, 8r³].
        radius = r * np.cbrt(1.0 + 7.0 * rng.random((b, k, 1)))
        cand = (front[:, None, :] + direction * radius).reshape(-1, 3)
        if period is not None:
            cand = np.mod(cand, period)
            cand[cand >= period] = 0.0  # x mod p rounds up to p for tiny negative x
        if in_region is not None:
            cand = cand[in_region(cand)]
        for tree in reversed(trees):
            if cand.shape[0] == 0:
                break
            dist, _ = tree.query(cand, k=1, distance_upper_bound=r)
            cand = cand[~(dist < r)]
        if cand.shape[0] == 0:
            break
        pairs = tree_of(cand).query_pairs(r, output_type="ndarray")
        order = rng.permutation(cand.shape[0]).astype(np.int64)
        front = cand[_independent_set(cand.shape[0], pairs, order)]
        chunks.append(front)
        trees.append(tree_of(front))
        while len(trees) > 1 and trees[-2].n <= 2 * trees[-1].n:
            trees[-2:] = [tree_of(np.concatenate([trees[-2].data, trees[-1].data]))]
    return np.concatenate(chunks)


def periodic_tile(index: int) -> np.ndarray:
    """Periodic Poisson-disk tile ``index`` of separation 1 (cached per process).

    Bridson growth on the 3-torus ``[0, TILE_SEPARATIONS)³``: distances wrap around, so
    copies of the tile placed side by side are a seamless Poisson-disk set (every pair
    ≥ 1 apart across the seams too). Tile ``i`` is generated from its own fixed seed,
    independent of any caller's generator, so every process builds the same tiles.

    Returns
    -------
    points : (N, 3) float64 in ``[0, TILE_SEPARATIONS)³`` (N ≈ 62.5 K, ~4 s to build
        on one core), read-only.
    """
    i = int(index)
    if not 0 <= i < TILE_COUNT:
        raise ValueError(f"tile index must lie in [0, {TILE_COUNT}), got {index!r}")
    key = (i, float(TILE_SEPARATIONS))
    tile = _TILES.get(key)
    if tile is None:
        rng = np.random.default_rng([_TILE_SEED, i])
        seed = rng.uniform(0.0, TILE_SEPARATIONS, 3)
        tile = _grow(seed, 1.0, rng, PD_NCANDIDATES, None, TILE_SEPARATIONS)
        tile.flags.writeable = False
        _TILES[key] = tile
    return tile


def _tiled_fill(lo: np.ndarray, hi: np.ndarray, r: float, rng: np.random.Generator) -> np.ndarray:
    """Cover the box ``[lo, hi]`` with one randomly rotated and shifted periodic tile.

    World position of tile point ``t`` in copy ``n`` (integer 3-vector):
    ``x = o + R · r (t + T n)``. Returns ``(N, 3) float64`` points inside the box.
    """
    period = TILE_SEPARATIONS
    tile = periodic_tile(int(rng.integers(TILE_COUNT)))
    rot = Rotation.random(rng=rng).as_matrix()
    origin = rng.uniform(0.0, period * r, 3)
    corners = np.array([[(lo, hi)[(c >> a) & 1][a] for a in range(3)] for c in range(8)])
    u = (corners - origin) @ rot / r  # tile coordinates of the box corners
    n_lo = np.floor(u.min(axis=0) / period).astype(np.int64)
    n_hi = np.floor(u.max(axis=0) / period).astype(np.int64)
    parts = []
    for n in np.stack(np.meshgrid(*(np.arange(a, b + 1) for a, b in zip(n_lo, n_hi)), indexing="ij"), -1).reshape(
        -1, 3
    ):
        x = origin + (r * (tile + period * n)) @ rot.T
        parts.append(x[np.all((x >= lo) & (x <= hi), axis=1)])
    return np.concatenate(parts)


def separation_for_ppc(ppc: float, dx: float) -> float:
    """Poisson-disk separation r giving ``ppc`` particles per cell: ``Δx·(PD_DENSITY/ppc)^⅓``."""
    return _positive(dx, "dx") * (PD_DENSITY / _positive(ppc, "ppc")) ** (1.0 / 3.0)


# --------------------------------------------------------------------------- bodies


def _ball(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    """(n, 3) float64 displacements uniform in a ball of ``radius``."""
    d = rng.standard_normal((n, 3))
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    return d * (radius * np.cbrt(rng.random((n, 1))))


def sample_particles(
    shape: Shape,
    dx: float,
    ppc: float,
    rng: np.random.Generator,
    *,
    gap: float = GAP_CELLS,
    jitter: float = JITTER_FRACTION,
    jitter_mode: Literal["cut", "resample"] = "cut",
    max_depth: float | None = None,
    method: Literal["bridson", "tiled"] = "bridson",
) -> np.ndarray:
    """Particles filling ``shape``'s volume at ``ppc`` particles per cell (paper §3.4).

    Parameters
    ----------
    shape : any :class:`~training.shapes.Shape`; particles fill ``{φ < −gap}`` within
        its bounding box (for :class:`~training.shapes.Inverted`, the box minus the body).
        With ``method="bridson"`` the body must be connected (the set grows from one
        seed), which every training shape and strategy is; isolated particles come
        from :func:`sample_isolated` instead.
    dx : float, cell size Δx (world units).
    ppc : float, target particles per cell Δx³ deep inside (paper: 0.5, 1, 2, 4).
    rng : numpy Generator, the only source of randomness.
    gap : float, Δx units; every particle has ``φ < −gap·Δx``.
    jitter : float, displacement radius as a fraction of the separation, in [0, 1).
    jitter_mode : "cut" jitters the Poisson set, then keeps the points inside (uniform
        density up to the cut; see the module docstring); "resample" keeps the points
        inside, then jitters each one, re-drawing the displacement up to 8 times for
        those that would leave and leaving the rest unmoved.
    max_depth : float or None, Δx units; if given, only particles with
        ``φ > −max_depth·Δx`` are made. Training blocks never see deeper ones: a 10³
        block on a node with |φ| ≤ 2Δx has cell centres at most 2 + 4.5·√3 ≈ 9.8Δx
        deep, their features use particles up to R = 3Δx deeper, and those particles'
        densities use particles 3Δx deeper still, so 16 leaves every feature of such
        blocks unchanged. Saves the interior of big bodies.
    method : "bridson" grows a Poisson-disk set over the body (:func:`poisson_disk`);
        "tiled" covers it with copies of a cached periodic Poisson-disk tile
        (:func:`periodic_tile`) under a random rotation and shift — the same local
        statistics (the tile is a Bridson set on a 3-torus, seamless, larger than any
        training sample's receptive field) at ~100× less cost per body, but every
        body reuses one of :data:`TILE_COUNT` patterns (the jitter is fresh).

    Returns
    -------
    particles : (N, 3) float64, world positions; possibly empty if nothing of the body
        is thicker than the gaps.
    """
    if not isinstance(shape, Shape):
        raise ValueError(f"shape must be a training.shapes.Shape, got {type(shape).__name__}")
    rng = _check_rng(rng)
    dx = _positive(dx, "dx")
    r = separation_for_ppc(ppc, dx)
    g = float(gap)
    if not (g >= 0.0 and math.isfinite(g)):
        raise ValueError(f"gap must be finite and ≥ 0 (Δx units), got {gap!r}")
    a = float(jitter)
    if not 0.0 <= a < 1.0:
        raise ValueError(f"jitter must lie in [0, 1) (fraction of the separation), got {jitter!r}")
    if jitter_mode not in ("cut", "resample"):
        raise ValueError(f"jitter_mode must be 'cut' or 'resample', got {jitter_mode!r}")
    if method not in ("bridson", "tiled"):
        raise ValueError(f"method must be 'bridson' or 'tiled', got {method!r}")
    depth = None if max_depth is None else _positive(max_depth, "max_depth") * dx
    amp = a * r
    limit = -g * dx
    # The tile has no boundary, so only the jitter needs room beyond the cut.
    margin = amp if method == "tiled" else _MARGIN_SEPARATIONS * r + amp

    lo, hi = shape.bounding_box()
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)

    def grow_region(x: np.ndarray) -> np.ndarray:
        phi = shape.sdf(x)
        ok = phi < margin
        if depth is not None:
            ok &= phi > -(depth + margin)
        return ok

    def keep(x: np.ndarray) -> np.ndarray:
        phi = shape.sdf(x)
        ok = (phi < limit) & np.all((x >= lo) & (x <= hi), axis=1)
        if depth is not None:
            ok &= phi > -depth
        return ok

    if method == "tiled":
        pts = _tiled_fill(lo - margin, hi + margin, r, rng)
        pts = pts[grow_region(pts)]
    else:
        pts = poisson_disk(lo - margin, hi + margin, r, rng, inside=grow_region)
    if pts.shape[0] == 0 or amp == 0.0:
        return pts[keep(pts)] if pts.shape[0] else pts
    if jitter_mode == "cut":
        pts = pts + _ball(rng, pts.shape[0], amp)
        return pts[keep(pts)]
    pts = pts[keep(pts)]
    out = pts.copy()
    todo = np.arange(pts.shape[0])
    for _ in range(8):
        if todo.size == 0:
            break
        trial = pts[todo] + _ball(rng, todo.size, amp)
        ok = keep(trial)
        out[todo[ok]] = trial[ok]
        todo = todo[~ok]
    return out


def sample_isolated(
    rng: np.random.Generator,
    dx: float,
    count: int,
    extent: float | None = None,
    *,
    min_separation: float = KERNEL_RADIUS,
) -> tuple[np.ndarray, IsolatedParticles]:
    """A few scattered single particles and their target body (paper §3.4).

    Parameters
    ----------
    rng : numpy Generator.
    dx : float, cell size Δx; the target spheres have radius Δx.
    count : int ≥ 1, number of particles.
    extent : float or None, world edge of the cube ``[0, extent)³`` holding them;
        default ``ISOLATED_EXTENT_CELLS · Δx``.
    min_separation : float, Δx units, smallest distance between particles. The default
        is the kernel radius R = 3Δx: no particle lies in another's kernel support, so
        each particle's density is the single-particle value — the defining property
        of an isolated particle for the features (closer clusters are what low-ppc
        bodies are made of) — and the spheres are disjoint (≥ 2Δx apart).

    Returns
    -------
    particles : (count, 3) float64, world positions.
    body : :class:`~training.shapes.IsolatedParticles` with radius Δx at those positions.
    """
    rng = _check_rng(rng)
    dx = _positive(dx, "dx")
    n = int(count)
    if n < 1 or n != count:
        raise ValueError(f"count must be an integer ≥ 1, got {count!r}")
    side = ISOLATED_EXTENT_CELLS * dx if extent is None else _positive(extent, "extent")
    sep = float(min_separation) * dx
    if not sep >= 2.0 * dx:
        raise ValueError(
            f"min_separation must be ≥ 2 (Δx units) so that the radius-Δx spheres are disjoint, got {min_separation!r}"
        )
    pts = np.empty((0, 3), dtype=np.float64)
    # Dart throwing: plenty of room for "a few" particles; give up loudly if crowded.
    for _ in range(1000):
        if pts.shape[0] == n:
            break
        x = rng.uniform(0.0, side, 3)
        if pts.shape[0] == 0 or np.min(np.linalg.norm(pts - x, axis=1)) >= sep:
            pts = np.vstack([pts, x])
    if pts.shape[0] < n:
        raise ValueError(
            f"could not place {n} particles {min_separation}Δx apart in a cube of edge {side:g} (placed {pts.shape[0]})"
        )
    return pts, IsolatedParticles(pts, dx)


# --------------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class Calibration:
    """Result of :func:`calibrate_separation`.

    Attributes
    ----------
    density : float, fitted ``c`` in ``n = c / r³`` (points per separation³).
    density_stderr : float, standard error of ``density`` over the measurements.
    exponent : float, free fit of ``p`` in ``n ∝ r^−p`` (3 for a scale-free sampler).
    separations : (S,) float64, separations measured (Δx units).
    densities : (S,) float64, measured points per Δx³ deep inside (mean over repeats).
    """

    density: float
    density_stderr: float
    exponent: float
    separations: np.ndarray
    densities: np.ndarray


def calibrate_separation(
    rng: np.random.Generator | None = None,
    *,
    ppcs: tuple[float, ...] = (8.0, 4.0, 2.0, 1.0, 0.5),
    box_separations: float = 40.0,
    repeats: int = 4,
) -> Calibration:
    """Measure the Poisson-disk number density and fit ``n = c / r³`` (→ :data:`PD_DENSITY`).

    For each separation (those :data:`PD_DENSITY` assigns to ``ppcs``, so the fit covers
    the densities in use) it fills a cube of ``box_separations`` separations and counts
    the points farther than 3r from the walls (Bridson packs denser against them).

    Parameters
    ----------
    rng : numpy Generator; default ``default_rng(20240601)``.
    ppcs, box_separations, repeats : measurement design (see above).
    """
    rng = np.random.default_rng(20240601) if rng is None else _check_rng(rng)
    seps = np.array([separation_for_ppc(p, 1.0) for p in ppcs])
    per_sep, products = [], []
    for s in seps:
        side = box_separations * s
        inner = (box_separations - 2 * _MARGIN_SEPARATIONS) * s
        vals = []
        for _ in range(int(repeats)):
            p = poisson_disk(np.zeros(3), np.full(3, side), s, rng)
            deep = np.all((p > _MARGIN_SEPARATIONS * s) & (p < side - _MARGIN_SEPARATIONS * s), axis=1)
            vals.append(deep.sum() / inner**3)
        per_sep.append(np.mean(vals))
        products.extend(v * s**3 for v in vals)
    products_a = np.asarray(products)
    slope = np.polyfit(np.log(seps), np.log(per_sep), 1)[0]
    return Calibration(
        density=float(products_a.mean()),
        density_stderr=float(products_a.std(ddof=1) / math.sqrt(products_a.size))
        if products_a.size > 1
        else float("nan"),
        exponent=float(-slope),
        separations=seps,
        densities=np.asarray(per_sep),
    )


def benchmark_poisson(
    n_target: int = 50_000, *, with_scipy: bool = True, seed: int = 0
) -> dict[str, tuple[int, float]]:
    """Time :func:`poisson_disk` (and scipy's ``qmc.PoissonDisk``) on ≈``n_target`` points.

    Returns ``{"own": (points, seconds), "scipy": (points, seconds)}``.
    """
    side = (n_target / PD_DENSITY) ** (1.0 / 3.0)
    out: dict[str, tuple[int, float]] = {}
    t = time.perf_counter()
    p = poisson_disk(np.zeros(3), np.full(3, side), 1.0, np.random.default_rng(seed))
    out["own"] = (p.shape[0], time.perf_counter() - t)
    if with_scipy:
        from scipy.stats import qmc

        t = time.perf_counter()
        engine = qmc.PoissonDisk(
            3, radius=1.0, rng=np.random.default_rng(seed), l_bounds=[0.0] * 3, u_bounds=[side] * 3
        )
        q = engine.fill_space()
        out["scipy"] = (q.shape[0], time.perf_counter() - t)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m training.sampling", description="Calibrate or time the Poisson-disk sampler."
    )
    ap.add_argument("what", choices=("calibrate", "benchmark"))
    ap.add_argument("--points", type=int, default=50_000, help="benchmark size")
    ap.add_argument("--no-scipy", action="store_true", help="benchmark only our sampler")
    args = ap.parse_args(argv)
    if args.what == "calibrate":
        c = calibrate_separation()
        print(f"PD_DENSITY = {c.density:.4f} ± {c.density_stderr:.4f}  (exponent {c.exponent:.4f})")
        for s, n in zip(c.separations, c.densities):
            print(f"  r = {s:.4f} Δx: {n:.4f} points/Δx³ → ppc {n:.3f}, c = {n * s**3:.4f}")
    else:
        for name, (n, sec) in benchmark_poisson(args.points, with_scipy=not args.no_scipy).items():
            print(f"{name:6s}: {n} points in {sec:.2f} s ({1e6 * sec / n:.1f} µs per point)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
