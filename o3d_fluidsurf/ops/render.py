"""A picture of a mesh, with no display and no GPU (matplotlib, Agg); writing it: :mod:`o3d_fluidsurf.formats.images`.

Open3D's offscreen renderer needs Vulkan/EGL and its first frame can take minutes on
a CPU-only machine; a shaded matplotlib projection is enough for demos and reports.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["render_mesh_image"]


def render_mesh_image(
    mesh: Any,
    *,
    title: str | None = None,
    view: tuple[float, float] = (25.0, -60.0),
    max_triangles: int = 120_000,
    size_px: int = 900,
    color: tuple[float, float, float] = (0.35, 0.6, 0.9),
    up: str = "z",
) -> np.ndarray:
    """Render an ``open3d.geometry.TriangleMesh`` with Lambert shading.

    Parameters
    ----------
    view : (elevation, azimuth) in degrees.
    max_triangles : meshes above this are decimated (quadric) for the picture only.
    up : "z" or "y", the world axis drawn vertical (SPlisHSPlasH and Houdini are y-up).

    Returns
    -------
    (size_px, size_px, 4) uint8, the RGBA picture.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    if len(mesh.triangles) > max_triangles:
        mesh = mesh.simplify_quadric_decimation(max_triangles)
    v = np.asarray(mesh.vertices)
    if up == "y":  # cyclic (x, y, z) → (z, x, y): right-handed, y drawn vertical
        v = v[:, [2, 0, 1]]
    f = np.asarray(mesh.triangles)
    fig = plt.figure(figsize=(size_px / 100, size_px / 100), dpi=100)
    ax = fig.add_subplot(projection="3d")
    if len(f):
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        elev, azim = np.radians(view)
        eye = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
        light = eye + np.array([0.3, 0.2, 0.6])
        light /= np.linalg.norm(light)
        shade = 0.25 + 0.75 * np.clip(n @ light, 0, 1)
        colors = np.clip(np.asarray(color)[None, :] * shade[:, None] + 0.15 * shade[:, None] ** 8, 0, 1)
        ax.add_collection3d(Poly3DCollection(tri, facecolors=colors, edgecolors="none", linewidths=0))
        lo, hi = v.min(0), v.max(0)
        c, r = (lo + hi) / 2, 0.42 * (hi - lo).max()
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(c[2] - r, c[2] + r)
    ax.view_init(elev=view[0], azim=view[1])
    ax.set_box_aspect((1, 1, 1))
    ax.set_axis_off()
    if title:
        ax.set_title(title)
    fig.subplots_adjust(0, 0, 1, 1)
    try:
        fig.canvas.draw()
        return np.array(fig.canvas.buffer_rgba(), dtype=np.uint8)  # type: ignore[attr-defined]
    finally:
        plt.close(fig)
