"""Pictures written as PNG files, atomically (the drawing is :mod:`o3d_fluidsurf.ops.render`'s)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from o3d_fluidsurf.errors import InputError
from o3d_fluidsurf.formats.atomic import atomic_output
from o3d_fluidsurf.formats.checks import check_png_file
from o3d_fluidsurf.ops.render import render_mesh_image

__all__ = ["write_png", "render_mesh_png"]


def write_png(image: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """Write ``image`` — ``(H, W, 3 | 4) uint8``, RGB(A) — as a PNG file at ``path``, atomically."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] not in (3, 4) or image.dtype != np.uint8:
        raise InputError(f"image must be an (H, W, 3 or 4) uint8 array, got {image.shape} {image.dtype}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, verify=check_png_file, expected_bytes=image.nbytes) as tmp:
        matplotlib.image.imsave(tmp, image, format="png")
    return path


def render_mesh_png(mesh: Any, path: str | os.PathLike[str], **options: Any) -> Path:
    """:func:`~o3d_fluidsurf.ops.render.render_mesh_image` of ``mesh`` (same keyword options), written to ``path``."""
    return write_png(render_mesh_image(mesh, **options), path)
