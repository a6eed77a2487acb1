"""Anisotropic kernels: Yu & Turk 2013 ("Reconstructing surfaces of particle-based
fluids using anisotropic kernels", ACM TOG 32(1)) and the Pahi variant (Stomakhin et
al. 2023, "Pahi: a unified water pipeline and toolset"), which stretches the kernels
by the square roots of the covariance's singular values instead of the values.

Per particle ``i`` with neighbours ``j`` within ``r = 2 h_s`` (``h_s`` the smoothing
length, weights ``w_ij = 1 − (|x_i − x_j| / r)³``, ``j = i`` included):

1. kernel centre, a Laplacian smoothing: ``x̄_i = (1 − λ) x_i + λ x_i^w`` with
   ``x_i^w = Σ_j w_ij x_j / Σ_j w_ij`` and ``λ = 0.9``;
2. weighted covariance ``C_i = Σ_j w_ij (x_j − x_i^w)(x_j − x_i^w)ᵀ / Σ_j w_ij = R Σ Rᵀ``,
   eigenvalues ``σ_1 >= σ_2 >= σ_3``, clamped to ``σ̃_k = max(σ_k, σ_1 / k_r)``, ``k_r = 4``;
3. stretch ``s_k = (σ̃_k / σ_full)^p`` with ``p = 1`` (Yu & Turk) or ``p = 1/2`` (Pahi);
   particles with fewer than ``N_ε = 25`` neighbours get ``s_k = k_n = 0.5``;
4. ``G_i = (1 / h_s) R diag(1 / s_k) Rᵀ`` and the colour field
   ``f(x) = Σ_j V_j det(G_j) P(|G_j (x − x̄_j)|) / π``, ``P`` the M4 cubic spline
   (support 2), ``V_j = 1 / Σ_k W(|x_j − x_k|, h_s)`` the particle volume ``m_j / ρ_j``
   from the isotropic SPH density at the original positions.

The surface is the level ``f = iso`` (``iso = 0.5``: ``f ≈ 1`` inside, 0 outside) and
``φ = (iso − f) · scale``, ``scale`` the distance per unit of ``f`` at a flat surface of
the isotropic kernel (:func:`~._common.flat_level_scale`), clamped to ``±band``.

Choices that are ours (the papers' own values do not carry over, or are not stated):

- ``k_s``. Yu & Turk scale the covariance by ``k_s = 1400`` in their length unit; its
  role (our reading) is that a particle with a full neighbourhood gets a kernel close
  to the isotropic one.
  A fixed number is not dimensionless (σ is a squared length), so we use
  ``k_s = 1 / σ_full`` where ``σ_full = 0.15 r²`` is the eigenvalue of ``C`` for a
  uniformly filled ball of radius ``r`` under these weights (``∫ w x² / ∫ w``); a
  particle deep inside then gets ``G ≈ I / h_s`` exactly as intended. For the Pahi
  variant the same normalisation gives ``s_k = (σ̃_k / σ_full)^{1/2}``, dimensionless.
  The clamp ``σ̃_k >= σ_1 / k_r`` acts on σ in both variants, so Pahi's kernels are at
  most ``√k_r = 2`` times longer than wide, Yu & Turk's ``k_r = 4`` times.
- ``h_s = 1.25 Δp`` (``r = 2.5 Δp``): a full neighbourhood then holds ~65 particles and a
  particle at a flat free surface ~33, more than ``N_ε = 25``, so the anisotropy acts
  where it matters (with ``r = 2Δp`` surface particles would fall back to ``k_n``).
- ``iso = 0.5``; Zhao et al. 2024 do not give their settings for this baseline.

The kernel (M4 cubic spline, ``σ = 1/π``, support ``2 h_s``), the weights and the
isotropic fallback follow Yu & Turk as implemented in PhysBAM
(``SURFACE_RECONSTRUCTION_ANISOTROPIC_KERNAL``, C. Jiang 2013), except that PhysBAM
falls back to ``k_n`` at ``<= N_ε`` neighbours where we use ``< N_ε``.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import numpy as np

from o3d_fluidsurf.baselines._common import (
    DEFAULT_BAND_H,
    check_inputs,
    cubic_spline,
    flat_level_scale,
    make_scatter,
    neighbor_pairs,
    neighbor_sums,
    splat_kernels,
    surface_from_blocks,
)
from o3d_fluidsurf.errors import InputError
from o3d_fluidsurf.structures.particles import check_voxel_size
from o3d_fluidsurf.surface import FluidSurface

__all__ = ["KernelParams", "anisotropic", "kernel_matrices", "pahi", "yu_turk"]

Variant = Literal["yu_turk", "pahi"]

#: ``∫ w(d) x² dV / ∫ w(d) dV`` over a ball of radius r for ``w = 1 − (d / r)³``, in r².
SIGMA_FULL = 0.15


class KernelParams(dict):
    """Per-particle kernels (a plain dict with documented keys).

    centres : (N, 3) float64, smoothed kernel centres ``x̄``.
    g : (N, 3, 3) float64, ``G`` in inverse world units.
    det : (N,) float64, ``det G``.
    volume : (N,) float64, ``V = m / ρ`` (world units³).
    sigma : (N, 3) float64, eigenvalues of ``C`` in descending order (world units²).
    axes : (N, 3, 3) float64, eigenvectors, column ``k`` for ``sigma[:, k]``.
    stretch : (N, 3) float64, ``s_k`` (dimensionless).
    neighbours : (N,) int64, neighbours within ``r`` (the particle itself excluded).
    """


def kernel_matrices(
    positions: np.ndarray,
    smoothing_length: float,
    *,
    variant: Variant = "yu_turk",
    lam: float = 0.9,
    k_r: float = 4.0,
    k_n: float = 0.5,
    n_eps: int = 25,
    neighbor_method: str = "cells",
) -> KernelParams:
    """Kernel centres, anisotropy matrices ``G`` and volumes of every particle.

    Parameters
    ----------
    positions : (N, 3) float64, particles.
    smoothing_length : float, ``h_s`` (world units); the neighbourhood radius is ``2 h_s``.
    variant : "yu_turk" (``s = σ̃ / σ_full``) or "pahi" (``s = (σ̃ / σ_full)^{1/2}``).
    lam, k_r, k_n, n_eps : Yu & Turk's λ, k_r, k_n and N_ε.
    neighbor_method : "cells" (default, a compiled cell list, :func:`~._common.neighbor_sums`),
        or the pair lists of :func:`~._common.neighbor_pairs` ("kdtree", "scipy", "open3d", "brute").
    """
    if variant not in ("yu_turk", "pahi"):
        raise InputError(f"variant must be 'yu_turk' or 'pahi', got {variant!r}")
    if not 0.0 <= lam <= 1.0:
        raise InputError(f"lam must lie in [0, 1], got {lam!r}")
    if k_r < 1.0:
        raise InputError(f"k_r must be >= 1, got {k_r!r}")
    check_voxel_size(k_n, name="k_n")
    n = positions.shape[0]
    hs = smoothing_length
    r = 2.0 * hs
    if neighbor_method == "cells":
        sums = neighbor_sums(positions, r, hs)
    else:  # the reference: the same sums over explicit pairs
        q, j, d2 = neighbor_pairs(positions, r, method=neighbor_method)
        d = np.sqrt(d2)
        x = d / r
        w = 1.0 - x * x * x
        # offsets from the particle itself keep the sums well conditioned far from the origin
        off = positions[j] - positions[q]
        cols = [w] + [w * off[:, a] for a in range(3)]
        cols += [w * off[:, a] * off[:, b] for a in range(3) for b in range(a, 3)]
        cols += [np.ones_like(w), cubic_spline(d / hs)]
        sums = np.stack([np.bincount(q, weights=c, minlength=n) for c in cols], axis=1)
    sw = sums[:, 0]
    mean = sums[:, 1:4] / sw[:, None]
    centres = positions + lam * mean
    cov = np.empty((n, 3, 3), np.float64)
    for c, (a, b) in enumerate([(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]):
        cab = sums[:, 4 + c] / sw - mean[:, a] * mean[:, b]
        cov[:, a, b] = cab
        cov[:, b, a] = cab
    sigma, axes = np.linalg.eigh(cov)  # ascending
    sigma = np.maximum(sigma[:, ::-1], 0.0)
    axes = axes[:, :, ::-1]
    clamped = np.maximum(sigma, sigma[:, :1] / k_r)
    ratio = clamped / (SIGMA_FULL * r * r)
    stretch = ratio if variant == "yu_turk" else np.sqrt(ratio)
    neighbours = np.rint(sums[:, 10]).astype(np.int64) - 1
    sparse = (neighbours < n_eps) | (stretch[:, 2] <= 0.0)
    stretch[sparse] = k_n
    g = np.einsum("nik,nk,njk->nij", axes, 1.0 / (hs * stretch), axes)
    det = 1.0 / np.prod(hs * stretch, axis=1)
    # isotropic SPH density at the original positions (M4 cubic, support 2 h_s = r)
    wsum = sums[:, 11] / (np.pi * hs**3)
    volume = 1.0 / wsum
    return KernelParams(
        centres=centres,
        g=g,
        det=det,
        volume=volume,
        sigma=sigma,
        axes=axes,
        stretch=stretch,
        neighbours=neighbours,
    )


def anisotropic(
    positions: Any,
    *,
    voxel_size: float,
    particle_spacing: float,
    variant: Variant = "yu_turk",
    smoothing_factor: float = 1.25,
    iso: float = 0.5,
    lam: float = 0.9,
    k_r: float = 4.0,
    k_n: float = 0.5,
    n_eps: int = 25,
    band: float = DEFAULT_BAND_H,
    neighbor_method: str = "cells",
) -> FluidSurface:
    """Anisotropic-kernel surface (Yu & Turk 2013, or Pahi with ``variant="pahi"``).

    Parameters
    ----------
    positions, voxel_size, particle_spacing, band : as every baseline takes them (:mod:`o3d_fluidsurf.baselines`).
    variant : "yu_turk" or "pahi" (square roots of the singular values).
    smoothing_factor : float, ``h_s`` in units of Δp (default 1.25; neighbourhood ``2 h_s``).
    iso : float in (0, 1), level of the colour field (default 0.5).
    lam, k_r, k_n, n_eps : Yu & Turk's λ = 0.9, k_r = 4, k_n = 0.5, N_ε = 25.
    neighbor_method : neighbour search, see :func:`~._common.neighbor_pairs`.

    Returns
    -------
    FluidSurface with φ = (iso − f) · scale, negative inside.
    """
    t0 = time.perf_counter()
    p, h, dp, band_w = check_inputs(positions, voxel_size, particle_spacing, band)
    hs = dp * check_voxel_size(smoothing_factor, name="smoothing_factor")
    _, scale = flat_level_scale(lambda rr: cubic_spline(rr / hs) / (np.pi * hs**3), 2.0 * hs, iso)
    kp = kernel_matrices(
        p, hs, variant=variant, lam=lam, k_r=k_r, k_n=k_n, n_eps=int(n_eps), neighbor_method=neighbor_method
    )
    t1 = time.perf_counter()
    # the support |G y| < 2 is the ellipsoid y = G⁻¹ z, |z| < 2: its half-extent on axis a
    # is 2 |row a of G⁻¹|, G⁻¹ = h_s R diag(s) Rᵀ
    ginv_rows = np.einsum("nik,nk,njk->nij", kp["axes"], hs * kp["stretch"], kp["axes"])
    reach = 2.0 * np.linalg.norm(ginv_rows, axis=2) * (1.0 + 1e-9)
    sc = make_scatter(kp["centres"], h, reach)
    acc = np.zeros((sc.n_blocks, 8, 8, 8), np.float64)
    # node units: G scales by h, the weight V det(G) / π is dimensionless
    splat_kernels().scatter_aniso(
        sc.block_coords,
        sc.offsets,
        sc.particles,
        sc.u,
        np.ascontiguousarray(kp["g"] * h),
        np.ascontiguousarray(reach / h),
        kp["volume"] * kp["det"] / np.pi,
        acc,
    )
    # no kernel reaches the node: as far outside as the band says
    phi = np.where(acc > 0.0, (iso - acc) * scale, band_w)
    stats = {
        "method": variant,
        "smoothing_length": hs,
        "iso": iso,
        "scale": scale,
        "isotropic_particles": int((kp["neighbours"] < n_eps).sum()),
        "band": band_w,
        "seconds_kernels": t1 - t0,
        "seconds": time.perf_counter() - t0,
    }
    return surface_from_blocks(sc, phi, h, band_w, stats)


def yu_turk(positions: Any, *, voxel_size: float, particle_spacing: float, **options: Any) -> FluidSurface:
    """Yu & Turk 2013 anisotropic kernels (stretch by the covariance's singular values)."""
    return anisotropic(
        positions, voxel_size=voxel_size, particle_spacing=particle_spacing, variant="yu_turk", **options
    )


def pahi(positions: Any, *, voxel_size: float, particle_spacing: float, **options: Any) -> FluidSurface:
    """The Pahi variant: stretch by the square roots of the singular values."""
    return anisotropic(positions, voxel_size=voxel_size, particle_spacing=particle_spacing, variant="pahi", **options)
