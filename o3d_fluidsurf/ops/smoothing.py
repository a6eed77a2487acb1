"""Smoothing of a narrow-band level set (before meshing) and of meshes, without folds.

``field`` (:func:`smooth_level_set`), in the manner of OpenVDB's ``LevelSetFilter``
followed by its ``LevelSetTracker``: each iteration is

1. explicit steps of mean-curvature flow ``φ ← φ + Δt κ|∇φ|`` on the band's nodes
   (second-order central differences, the 3×3×3 neighbourhood; the speed is 0 where
   ``|∇φ|`` vanishes, so a clamped plateau stays put): by default a Taubin pair, one
   step of ``Δt = λ·h²/4`` and one of ``μ·h²/4`` (λ = 0.5, μ = −0.47), which flattens
   bumps a few cells wide but leaves droplets, filaments and the rims of thin sheets
   nearly where they are (plain flow, ``taubin=None``, shrinks them away). ``|μ| < λ``
   keeps the pair's gain ``(1 − λk)(1 − μk)`` below 1 at every frequency; the mesh
   filter's μ = −0.53 amplifies the broad bumps slightly, which on a sphere of
   particles raised the RMS to the analytic sphere by 5 % at 25 iterations;
2. ``reinit_steps`` steps of the reinitialisation PDE ``φ_τ + S(φ₀)(|∇φ| − 1) = 0``
   (Godunov upwinding, ``Δτ = h/3``) with Russo & Smereka's sub-cell fix: nodes next to
   the zero crossing are pulled to ``φ₀ h / |Δφ₀|`` and so do not move the surface;
3. the volume correction: a constant shift ``φ ← φ + c`` with ``c`` chosen (Newton) so
   that the enclosed volume ``Σ H_ε(−φ) h³`` (cosine-smoothed Heaviside, ``ε = 1.5 h``)
   equals that of the input. Mean-curvature flow shrinks a shape; the shift gives the
   volume back (volume-preserving mean-curvature flow ``(κ − κ̄)|∇φ|``).

It works block by block on the sparse grid: each stored 8³ block that is not wholly
clamped to ``±band`` is gathered with a one-node halo (10³,
:meth:`~o3d_fluidsurf.structures.blocks.BlockGrid.gather_boxes`), in chunks, never as a
dense box around the band. The set of blocks stays the same (nodes outside it stay
``+band``). A surface taken from a field by marching cubes cannot fold, whatever the
field, so this smoothing never makes a self-intersecting mesh.

``laplacian`` (:func:`smooth_mesh_laplacian`): uniform Laplacian steps (λ = 0.5) on the
vertices with a step guard — a vertex's move is rejected when it flips one of its
triangles or leaves the slab ``|φ| ≤ guard_h · h`` of the unsmoothed field — and a
volume correction along the vertex normals at the end.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from o3d_fluidsurf.errors import InputError, InputTypeError
from o3d_fluidsurf.kernels import smoothing as _kernels
from o3d_fluidsurf.kernels.runtime import use_compiled
from o3d_fluidsurf.structures.blocks import BlockGrid
from o3d_fluidsurf.structures.level_set import LevelSet

if TYPE_CHECKING:  # pragma: no cover
    import open3d as o3d

__all__ = [
    "check_iterations",
    "check_smoothing_iso",
    "enclosed_volume",
    "mean_curvature_speed",
    "shift_level_set",
    "smooth_level_set",
    "smooth_mesh_laplacian",
]

L = TypeVar("L", bound=LevelSet)

#: Blocks per gathered chunk (10³ float64 each: 8 MB of halo boxes per 1,000 blocks).
_CHUNK = 1024
#: Half-width of the smoothed Heaviside of the volume estimate, in h.
_EPS_H = 1.5


def check_iterations(iterations: Any, name: str = "smooth_iters") -> int:
    """``iterations`` as an int ``>= 0``, else :class:`InputError`."""
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise InputError(f"{name} must be an integer >= 0, got {iterations!r}")
    return int(iterations)


def check_smoothing_iso(level: LevelSet, iso: float) -> None:
    """Smoothing needs the level to mesh inside the band where φ stays a distance.

    Raises
    ------
    InputError
        ``|iso| >= band − h`` (the outermost node layer is clamped, not smoothed).
    """
    limit = float(level.band) - float(level.voxel_size)
    if not math.isfinite(float(iso)) or abs(float(iso)) >= limit:
        raise InputError(
            f"iso={float(iso):g} lies outside the band that smoothing keeps a distance "
            f"(|iso| < band − h = {limit:g}); smooth without --iso or with a smaller one"
        )


# ----------------------------------------------------------------- the stencils
def _d1(p: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Central first differences at the inner nodes of halo boxes ``(k, n+2, n+2, n+2)``."""
    c = slice(1, -1)
    fx = (p[:, 2:, c, c] - p[:, :-2, c, c]) / (2.0 * h)
    fy = (p[:, c, 2:, c] - p[:, c, :-2, c]) / (2.0 * h)
    fz = (p[:, c, c, 2:] - p[:, c, c, :-2]) / (2.0 * h)
    return fx, fy, fz


def mean_curvature_speed(p: np.ndarray, h: float) -> np.ndarray:
    """``κ|∇φ|`` (1/length; κ the sum of the principal curvatures, positive on a convex
    body) at the inner nodes of halo boxes ``p (k, n+2, n+2, n+2)`` → ``(k, n, n, n)``.

    ``[φxx(φy²+φz²) + φyy(φx²+φz²) + φzz(φx²+φy²) − 2φxφyφxy − 2φxφzφxz − 2φyφzφyz] / |∇φ|²``,
    0 where ``|∇φ|`` is below 1 % (plateaus, medial points).
    """
    c = slice(1, -1)
    fx, fy, fz = _d1(p, h)
    mid = p[:, c, c, c]
    h2 = h * h
    fxx = (p[:, 2:, c, c] - 2.0 * mid + p[:, :-2, c, c]) / h2
    fyy = (p[:, c, 2:, c] - 2.0 * mid + p[:, c, :-2, c]) / h2
    fzz = (p[:, c, c, 2:] - 2.0 * mid + p[:, c, c, :-2]) / h2
    q = 4.0 * h2
    fxy = (p[:, 2:, 2:, c] - p[:, 2:, :-2, c] - p[:, :-2, 2:, c] + p[:, :-2, :-2, c]) / q
    fxz = (p[:, 2:, c, 2:] - p[:, 2:, c, :-2] - p[:, :-2, c, 2:] + p[:, :-2, c, :-2]) / q
    fyz = (p[:, c, 2:, 2:] - p[:, c, 2:, :-2] - p[:, c, :-2, 2:] + p[:, c, :-2, :-2]) / q
    x2, y2, z2 = fx * fx, fy * fy, fz * fz
    g2 = x2 + y2 + z2
    num = fxx * (y2 + z2) + fyy * (x2 + z2) + fzz * (x2 + y2) - 2.0 * (fx * fy * fxy + fx * fz * fxz + fy * fz * fyz)
    ok = g2 > 1e-4
    return np.divide(num, g2, out=np.zeros_like(num), where=ok)


def _reinit_step(p: np.ndarray, p0: np.ndarray, h: float, dtau: float) -> np.ndarray:
    """One Godunov step of ``φ_τ + S(φ₀)(|∇φ| − 1) = 0`` with Russo–Smereka's sub-cell fix.

    ``p``, ``p0``: halo boxes (current φ, φ at the start of the reinitialisation) →
    the inner nodes' new values.
    """
    c = slice(1, -1)
    mid = p[:, c, c, c]
    m0 = p0[:, c, c, c]
    pos = m0 >= 0.0
    sq = np.zeros_like(mid)
    near = np.zeros(mid.shape, dtype=bool)  # a 6-neighbour on the other side of the surface
    delta0 = np.zeros_like(mid)  # Russo–Smereka's |Δφ₀| (largest difference)
    cen2 = np.zeros_like(mid)
    for axis in range(3):
        lo = [c, c, c]
        hi = [c, c, c]
        lo[axis] = slice(None, -2)
        hi[axis] = slice(2, None)
        lo_t = (slice(None), *lo)
        hi_t = (slice(None), *hi)
        a = (mid - p[lo_t]) / h  # backward difference
        b = (p[hi_t] - mid) / h  # forward difference
        up = np.maximum(np.maximum(a, 0.0) ** 2, np.minimum(b, 0.0) ** 2)
        down = np.maximum(np.minimum(a, 0.0) ** 2, np.maximum(b, 0.0) ** 2)
        sq += np.where(pos, up, down)
        n_lo, n_hi = p0[lo_t], p0[hi_t]
        near |= (n_lo >= 0.0) != pos
        near |= (n_hi >= 0.0) != pos
        delta0 = np.maximum(delta0, np.maximum(np.abs(m0 - n_lo), np.abs(n_hi - m0)))
        cen2 += (0.5 * (n_hi - n_lo)) ** 2
    delta0 = np.maximum(np.maximum(delta0, np.sqrt(cen2)), 1e-9 * h)
    sign = m0 / np.sqrt(m0 * m0 + h * h)
    out = mid - dtau * sign * (np.sqrt(sq) - 1.0)
    # sub-cell fix: the nodes next to the surface keep their distance to it
    dist = h * m0 / delta0
    fixed = mid - (dtau / h) * (np.where(pos, 1.0, -1.0) * np.abs(mid) - dist)
    return np.where(near, fixed, out)


def _curvature_step(p: np.ndarray, h: float, dt: float, compiled: bool) -> np.ndarray:
    """``φ + dt κ|∇φ|`` at the inner nodes: the compiled kernel or the numpy reference."""
    if compiled:
        return _kernels.curvature_step(np.ascontiguousarray(p), h, dt)  # type: ignore[no-any-return]
    return p[:, 1:-1, 1:-1, 1:-1] + dt * mean_curvature_speed(p, h)


def _reinit(p: np.ndarray, p0: np.ndarray, h: float, dtau: float, compiled: bool) -> np.ndarray:
    """:func:`_reinit_step`: the compiled kernel or the numpy reference."""
    if compiled:
        return _kernels.reinit_step(np.ascontiguousarray(p), np.ascontiguousarray(p0), h, dtau)  # type: ignore[no-any-return]
    return _reinit_step(p, p0, h, dtau)


# -------------------------------------------------------------------- the grid
def _active_blocks(data: np.ndarray, band: float) -> np.ndarray:
    """Indices of the blocks with a node inside the band (not clamped to ±band)."""
    a = np.abs(data.reshape(data.shape[0], -1))
    return np.nonzero((a < band * (1.0 - 1e-6)).any(axis=1))[0]


def _sweep(
    grid: BlockGrid, active: np.ndarray, lows: np.ndarray, fn: Any, extra: BlockGrid | None = None
) -> np.ndarray:
    """``fn(halo boxes[, extra's halo boxes]) → (k, 8, 8, 8)`` over the active blocks, in chunks;
    returns a new data array (the inactive blocks copied)."""
    out = grid.data.copy()
    for s in range(0, active.shape[0], _CHUNK):
        idx = active[s : s + _CHUNK]
        p = grid.gather_boxes(lows[idx], grid.block + 2).astype(np.float64)
        if extra is None:
            res = fn(p)
        else:
            res = fn(p, extra.gather_boxes(lows[idx], grid.block + 2).astype(np.float64))
        out[idx] = res.astype(out.dtype)
    return out


def _heaviside(s: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Cosine-smoothed Heaviside ``H_ε(s)`` and its derivative."""
    t = np.clip(s / eps, -1.0, 1.0)
    inner = np.abs(s) < eps
    hv = 0.5 * (1.0 + t + np.sin(math.pi * t) / math.pi)
    dh = np.where(inner, 0.5 / eps * (1.0 + np.cos(math.pi * t)), 0.0)
    return hv, dh


def enclosed_volume(level: LevelSet) -> float:
    """Volume of ``{φ < 0}`` from the nodes: ``Σ H_ε(−φ) h³`` (world units³)."""
    h = float(level.voxel_size)
    phi = level.grid.data.astype(np.float64).ravel()
    hv, _ = _heaviside(-phi, _EPS_H * h)
    return float(hv.sum() * h**3)


def _volume_shift(data: np.ndarray, h: float, target: float, limit: float) -> float:
    """The constant ``c`` with ``Σ H_ε(−(φ + c)) h³ = target`` (Newton, |c| ≤ limit)."""
    eps = _EPS_H * h
    phi = data.astype(np.float64).ravel()
    reach = eps + limit
    deep = float(np.count_nonzero(phi <= -reach))
    band = phi[np.abs(phi) < reach]
    c = 0.0
    for _ in range(8):
        hv, dh = _heaviside(-(band + c), eps)
        g = (deep + hv.sum()) * h**3 - target
        d = -dh.sum() * h**3
        if d == 0.0:
            break
        step = -g / d
        c = float(np.clip(c + step, -limit, limit))
        if abs(step) < 1e-7 * h:
            break
    return c


def smooth_level_set(
    level: L,
    iterations: int,
    *,
    step: float = 0.25,
    reinit_steps: int = 1,
    preserve_volume: bool = True,
    taubin: tuple[float, float] | None = (0.5, -0.47),
) -> L:
    """``iterations`` of volume-preserving mean-curvature flow of φ on the band (module docstring).

    Parameters
    ----------
    level : LevelSet (or FluidSurface): not modified.
    iterations : int >= 0.
    step : float, the flow's time step in units of ``h²`` (at most 1/4, for stability).
    reinit_steps : int >= 0, reinitialisation steps per iteration.
    taubin : (λ, μ) or None. With a pair (default 0.5, −0.47), each iteration is two
        flow steps of ``λ·step·h²`` and ``μ·step·h²`` — Taubin's low-pass filter applied
        to the flow: a surface of uniform curvature (a droplet, a filament, the rim of
        a sheet) barely moves, while bumps a few cells wide are flattened. With None,
        one plain mean-curvature step of ``step·h²`` (OpenVDB's ``meanCurvature``),
        which eats spray and the rims of thin sheets (measured in docs/results.md).
    preserve_volume : bool, the constant shift that keeps the enclosed volume.

    Returns
    -------
    A new level set of the same type (same blocks, voxel size, origin, band); its
    ``stats["smoothing"]`` has ``method``, ``iterations``, ``volume_change`` (relative,
    from the node estimate :func:`enclosed_volume`, after the correction), ``shift``
    (world units, the total iso shift of the correction) and ``seconds``.
    """
    if not isinstance(level, LevelSet):
        raise InputTypeError(f"level must be a LevelSet (e.g. a FluidSurface), got {type(level).__name__}")
    n = check_iterations(iterations, "iterations")
    if not (isinstance(step, (int, float)) and 0.0 < float(step) <= 0.25):
        raise InputError(f"step must be in (0, 0.25] (units of h², stability), got {step!r}")
    reinit = check_iterations(reinit_steps, "reinit_steps")
    t0 = time.perf_counter()
    compiled = use_compiled()  # the module's one backend choice, handed to the sweeps
    h = float(level.voxel_size)
    band = float(level.band)
    grid = level.grid
    v0 = enclosed_volume(level)
    data = grid.data
    total_shift = 0.0
    if n > 0 and len(grid) > 0:
        active = _active_blocks(data, band)
        lows = grid.coords * grid.block - 1
        dt = float(step) * h * h
        dtau = h / 3.0
        weights = (1.0,) if taubin is None else (float(taubin[0]), float(taubin[1]))
        for _ in range(n):
            for k in weights:
                cur = BlockGrid(grid.keys, data, grid.fill)
                data = _sweep(cur, active, lows, lambda p, k=k: _curvature_step(p, h, k * dt, compiled))
                np.clip(data, -band, band, out=data)
            start = BlockGrid(grid.keys, data, grid.fill)
            for _r in range(reinit):
                cur = BlockGrid(grid.keys, data, grid.fill)
                data = _sweep(cur, active, lows, lambda p, p0: _reinit(p, p0, h, dtau, compiled), extra=start)
                np.clip(data, -band, band, out=data)
            if preserve_volume:
                c = _volume_shift(data, h, v0, limit=h)
                if c != 0.0:
                    sub = data[active]
                    inner = np.abs(sub) < band
                    sub[inner] += np.float32(c)
                    np.clip(sub, -band, band, out=sub)
                    data[active] = sub
                    total_shift += c
    out_grid = BlockGrid(grid.keys, np.ascontiguousarray(data), grid.fill)
    stats = dict(level.stats)
    result = replace(level, grid=out_grid, stats=stats)
    v1 = enclosed_volume(result)
    stats["smoothing"] = {
        "method": "field",
        "iterations": n,
        "volume_change": (v1 - v0) / v0 if v0 else 0.0,
        "shift": total_shift,
        "seconds": time.perf_counter() - t0,
    }
    return result


def shift_level_set(level: L, shift: float) -> L:
    """``φ + shift`` on the nodes inside the band (clamped to ±band): a new level set.

    For a distance field this offsets the surface by ``−shift`` along its normals
    (positive values shrink the body). ``stats`` are copied.
    """
    if not isinstance(level, LevelSet):
        raise InputTypeError(f"level must be a LevelSet, got {type(level).__name__}")
    band = float(level.band)
    data = level.grid.data.copy()
    inner = np.abs(data) < band
    data[inner] += np.float32(shift)
    np.clip(data, -band, band, out=data)
    return replace(level, grid=BlockGrid(level.grid.keys, data, level.grid.fill), stats=dict(level.stats))


# ------------------------------------------------------------- mesh smoothing
def _face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    c = v.mean(axis=0)
    a, b, d = v[f[:, 0]] - c, v[f[:, 1]] - c, v[f[:, 2]] - c
    return float(np.einsum("ij,ij->i", a, np.cross(b, d)).sum() / 6.0)


def smooth_mesh_laplacian(
    mesh: "o3d.geometry.TriangleMesh",
    iterations: int,
    level: LevelSet | None = None,
    *,
    lam: float = 0.5,
    guard_h: float = 0.3,
    preserve_volume: bool = True,
) -> tuple["o3d.geometry.TriangleMesh", dict[str, Any]]:
    """Guarded uniform-Laplacian smoothing of a mesh (module docstring, ``laplacian``).

    Parameters
    ----------
    mesh : open3d TriangleMesh, not modified.
    iterations : int >= 0.
    level : the level set the mesh came from (the ``|φ| ≤ guard_h · h`` guard), or None
        (only the flip guard).
    lam : float, the step towards the neighbours' average.
    guard_h : float, the slab half-width of the field guard, in h.
    preserve_volume : move the vertices along their normals at the end to restore the volume.

    Returns
    -------
    (smoothed mesh, report ``{"rejected_moves": int, "volume_change": float}``).
    """
    import open3d as o3d

    n = check_iterations(iterations, "iterations")
    v = np.asarray(mesh.vertices, dtype=np.float64).copy()
    f = np.asarray(mesh.triangles, dtype=np.int64)
    rejected = 0
    v_start = _signed_volume(v, f) if f.shape[0] else 0.0
    if n > 0 and f.shape[0] > 0:
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e = np.unique(np.sort(e, axis=1), axis=0)
        nv = v.shape[0]
        deg = np.bincount(e.ravel(), minlength=nv).astype(np.float64)
        limit = None if level is None else guard_h * float(level.voxel_size)
        for _ in range(n):
            acc = np.zeros_like(v)
            np.add.at(acc, e[:, 0], v[e[:, 1]])
            np.add.at(acc, e[:, 1], v[e[:, 0]])
            avg = acc / np.maximum(deg, 1.0)[:, None]
            cand = v + lam * (avg - v)
            ok = np.ones(nv, dtype=bool)
            if limit is not None:
                assert level is not None
                ok &= np.abs(level.sample(cand)) <= limit
            n_old = _face_normals(v, f)
            for _guard in range(4):
                trial = np.where(ok[:, None], cand, v)
                n_new = _face_normals(trial, f)
                flip = np.einsum("ij,ij->i", n_old, n_new) <= 0.25 * np.linalg.norm(n_old, axis=1) * np.linalg.norm(
                    n_new, axis=1
                )
                if not flip.any():
                    break
                bad = np.unique(f[flip].ravel())
                bad = bad[ok[bad]]
                if bad.size == 0:
                    break
                ok[bad] = False
            rejected += int((~ok).sum())
            v = np.where(ok[:, None], cand, v)
        if preserve_volume:
            out = o3d.geometry.TriangleMesh(
                o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32))
            )
            out.compute_vertex_normals()
            normals = np.asarray(out.vertex_normals)
            area = float(out.get_surface_area())
            vol = _signed_volume(v, f)
            if area > 0.0:
                v = v + ((v_start - vol) / area) * normals
    out = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))
    v_end = _signed_volume(v, f) if f.shape[0] else 0.0
    return out, {"rejected_moves": rejected, "volume_change": (v_end - v_start) / v_start if v_start else 0.0}
