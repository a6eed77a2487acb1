"""Compiled stencils of the level-set smoothing (:mod:`o3d_fluidsurf.ops.smoothing`).

Each kernel takes halo boxes ``(k, n+2, n+2, n+2)`` float64 (a block with a one-node
halo) and returns the inner ``(k, n, n, n)`` values. The numpy references are
``mean_curvature_speed`` and ``_reinit_step`` in :mod:`o3d_fluidsurf.ops.smoothing`;
``tests/test_smoothing.py`` compares them.
"""

from __future__ import annotations

import math

import numpy as np

from o3d_fluidsurf.kernels.runtime import njit, prange, serialised

__all__ = ["curvature_step", "reinit_step"]


@njit(cache=True)
def _curvature_box(p, h, dt, out):  # pragma: no cover - compiled
    n = out.shape[0]
    h2 = h * h
    q = 4.0 * h2
    for i in range(1, n + 1):
        for j in range(1, n + 1):
            for k in range(1, n + 1):
                m = p[i, j, k]
                fx = (p[i + 1, j, k] - p[i - 1, j, k]) / (2.0 * h)
                fy = (p[i, j + 1, k] - p[i, j - 1, k]) / (2.0 * h)
                fz = (p[i, j, k + 1] - p[i, j, k - 1]) / (2.0 * h)
                x2 = fx * fx
                y2 = fy * fy
                z2 = fz * fz
                g2 = x2 + y2 + z2
                speed = 0.0
                if g2 > 1e-4:
                    fxx = (p[i + 1, j, k] - 2.0 * m + p[i - 1, j, k]) / h2
                    fyy = (p[i, j + 1, k] - 2.0 * m + p[i, j - 1, k]) / h2
                    fzz = (p[i, j, k + 1] - 2.0 * m + p[i, j, k - 1]) / h2
                    fxy = (p[i + 1, j + 1, k] - p[i + 1, j - 1, k] - p[i - 1, j + 1, k] + p[i - 1, j - 1, k]) / q
                    fxz = (p[i + 1, j, k + 1] - p[i + 1, j, k - 1] - p[i - 1, j, k + 1] + p[i - 1, j, k - 1]) / q
                    fyz = (p[i, j + 1, k + 1] - p[i, j + 1, k - 1] - p[i, j - 1, k + 1] + p[i, j - 1, k - 1]) / q
                    num = (
                        fxx * (y2 + z2)
                        + fyy * (x2 + z2)
                        + fzz * (x2 + y2)
                        - 2.0 * (fx * fy * fxy + fx * fz * fxz + fy * fz * fyz)
                    )
                    speed = num / g2
                out[i - 1, j - 1, k - 1] = m + dt * speed


@serialised  # the launch lock: a sequence's pipeline meshes while the next frame reconstructs
@njit(cache=True, parallel=True)
def curvature_step(p: np.ndarray, h: float, dt: float) -> np.ndarray:  # pragma: no cover - compiled
    """``φ + dt · κ|∇φ|`` at the inner nodes of each halo box."""
    k = p.shape[0]
    n = p.shape[1] - 2
    out = np.empty((k, n, n, n), np.float64)
    for c in prange(k):
        _curvature_box(p[c], h, dt, out[c])
    return out


@njit(cache=True)
def _reinit_box(p, p0, h, dtau, out):  # pragma: no cover - compiled
    n = out.shape[0]
    for i in range(1, n + 1):
        for j in range(1, n + 1):
            for k in range(1, n + 1):
                m = p[i, j, k]
                m0 = p0[i, j, k]
                pos = m0 >= 0.0
                sq = 0.0
                near = False
                delta0 = 0.0
                cen2 = 0.0
                for axis in range(3):
                    if axis == 0:
                        lo, hi, lo0, hi0 = p[i - 1, j, k], p[i + 1, j, k], p0[i - 1, j, k], p0[i + 1, j, k]
                    elif axis == 1:
                        lo, hi, lo0, hi0 = p[i, j - 1, k], p[i, j + 1, k], p0[i, j - 1, k], p0[i, j + 1, k]
                    else:
                        lo, hi, lo0, hi0 = p[i, j, k - 1], p[i, j, k + 1], p0[i, j, k - 1], p0[i, j, k + 1]
                    a = (m - lo) / h
                    b = (hi - m) / h
                    if pos:
                        sq += max(max(a, 0.0) ** 2, min(b, 0.0) ** 2)
                    else:
                        sq += max(min(a, 0.0) ** 2, max(b, 0.0) ** 2)
                    if (lo0 >= 0.0) != pos or (hi0 >= 0.0) != pos:
                        near = True
                    delta0 = max(delta0, max(abs(m0 - lo0), abs(hi0 - m0)))
                    cen2 += (0.5 * (hi0 - lo0)) ** 2
                delta0 = max(max(delta0, math.sqrt(cen2)), 1e-9 * h)
                if near:
                    s = 1.0 if pos else -1.0
                    out[i - 1, j - 1, k - 1] = m - (dtau / h) * (s * abs(m) - h * m0 / delta0)
                else:
                    sign = m0 / math.sqrt(m0 * m0 + h * h)
                    out[i - 1, j - 1, k - 1] = m - dtau * sign * (math.sqrt(sq) - 1.0)


@serialised  # the launch lock: a sequence's pipeline meshes while the next frame reconstructs
@njit(cache=True, parallel=True)
def reinit_step(p: np.ndarray, p0: np.ndarray, h: float, dtau: float) -> np.ndarray:  # pragma: no cover - compiled
    """One Godunov reinitialisation step with the sub-cell fix at the inner nodes."""
    k = p.shape[0]
    n = p.shape[1] - 2
    out = np.empty((k, n, n, n), np.float64)
    for c in prange(k):
        _reinit_box(p[c], p0[c], h, dtau, out[c])
    return out
