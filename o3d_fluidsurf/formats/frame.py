"""Writing one frame's outputs (VDB level set, optional mesh) together and atomically.

With ``attributes``, per-particle attributes are interpolated (:mod:`.attributes`) onto
the mesh vertices (written as vertex attributes: PLY, VTK, VTU) and onto the level
set's band nodes (written as extra grids of the VDB file: ``vel`` for velocity, Houdini's
name, else the attribute's own name).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np

from o3d_fluidsurf.errors import InputError, InputTypeError
from o3d_fluidsurf.formats.atomic import atomic_output
from o3d_fluidsurf.formats.mesh_files import ATTRIBUTE_MESH_EXTENSIONS, write_mesh
from o3d_fluidsurf.formats.vdb import band_nodes, write_vdb
from o3d_fluidsurf.ops.attributes import default_radius, interpolate_attributes
from o3d_fluidsurf.ops.mesh_options import MeshOptions, mesh_level_set_arrays
from o3d_fluidsurf.structures.level_set import LevelSet
from o3d_fluidsurf.structures.particles import ATTRIBUTE_ALIASES, ParticleData, resolve_attribute

__all__ = ["VDB_GRID_NAMES", "check_attributes", "vdb_grid_name", "write_frame"]

#: VDB grid name of an attribute, by its canonical name (see ``ATTRIBUTE_ALIASES``);
#: attributes not listed keep their own name.
VDB_GRID_NAMES = {"velocity": "vel"}


def vdb_grid_name(attribute: str) -> str:
    """The extra-grid name for a particle attribute: ``vel`` for any velocity alias, else the name."""
    low = attribute.lower()
    for group in ATTRIBUTE_ALIASES:
        if low in group and group[0] in VDB_GRID_NAMES:
            return VDB_GRID_NAMES[group[0]]
    return attribute


def write_frame(
    surface: LevelSet,
    *,
    vdb_path: str | os.PathLike[str] | None,
    mesh_path: str | os.PathLike[str] | None = None,
    particles: ParticleData | None = None,
    attributes: Sequence[str] = (),
    radius: float | None = None,
    mesh_options: MeshOptions | None = None,
) -> list[Path]:
    """Write the VDB and/or mesh of one reconstruction; all files appear or none.

    Parameters
    ----------
    surface : LevelSet, the reconstruction (a :class:`~o3d_fluidsurf.surface.FluidSurface` is one).
    vdb_path : path of the OpenVDB level set, or None for no VDB.
    mesh_path : path of the mesh (extension picks the format), or None for no mesh.
    particles : ParticleData, the frame's particles (positions and per-particle
        attributes, :func:`o3d_fluidsurf.formats.particle_files.read_particle_data`); needed only when
        ``attributes`` is not empty.
    attributes : names (or aliases: ``"vel"``, ``"v"`` find ``"velocity"``) of
        per-particle attributes to interpolate onto the mesh vertices (mesh formats
        :data:`~o3d_fluidsurf.formats.mesh_files.ATTRIBUTE_MESH_EXTENSIONS`) and to write as extra VDB
        grids (float scalars → FloatGrid, float 3-vectors → Vec3SGrid).
    radius : float or None, the interpolation kernel's support in world units;
        default :func:`o3d_fluidsurf.ops.attributes.default_radius` (``3 Δx``).
    mesh_options : MeshOptions or None, passed to :func:`~o3d_fluidsurf.ops.mesh_options.mesh_level_set`
        (level, decimation, smoothing, box cut, ∇φ normals, check); what they did is
        in ``surface.stats["mesh"]`` afterwards.

    Returns
    -------
    paths : the files written, in the order VDB, mesh.

    Raises
    ------
    InputError
        An attribute is missing (the message lists the available ones), cannot be a
        VDB grid (not a float scalar or 3-vector), attributes without particles, or a
        mesh format that keeps no attributes. Raised before anything is computed.
    InputTypeError
        ``particles`` is not a ParticleData or ``attributes`` is a bare str.
    """
    if not isinstance(surface, LevelSet):
        raise InputTypeError(
            f"surface must be a FluidSurface (from reconstruct()) or a LevelSet, got {type(surface).__name__}"
        )
    names = check_attributes(particles, attributes, vdb_path=vdb_path, mesh_path=mesh_path)
    vertex_values: dict[str, np.ndarray] = {}
    extra_grids: dict[str, np.ndarray] = {}
    if mesh_options is not None and not isinstance(mesh_options, MeshOptions):
        raise InputTypeError(f"mesh_options must be a MeshOptions, got {type(mesh_options).__name__}")
    # arrays, not an Open3D mesh: the writers need no Open3D (about a second to import)
    mesh = None if mesh_path is None else mesh_level_set_arrays(surface, options=mesh_options)
    if names:
        particles = cast(ParticleData, particles)  # checked above
        r = default_radius(surface) if radius is None else radius
        vertices = np.asarray(mesh.vertices) if mesh is not None else np.zeros((0, 3))
        if vdb_path is not None:
            voxels = band_nodes(surface) * float(surface.voxel_size)
        else:
            voxels = np.zeros((0, 3))
        # one neighbour search for the mesh vertices and the VDB voxels together (each
        # point's value depends on its own neighbours only)
        got = interpolate_attributes(particles, names, np.concatenate([vertices, voxels]), r)
        nv = len(vertices)
        if mesh is not None:
            # float32 like the VDB grids: halves the file, far below the interpolation error
            vertex_values = {k: v[:nv].astype(np.float32) if v.dtype.kind == "f" else v[:nv] for k, v in got.items()}
        if vdb_path is not None:
            extra_grids = {vdb_grid_name(k): v[nv:] for k, v in got.items()}

    written: list[Path] = []
    # Every file is staged next to its target and moved into place only when all of
    # them were written, so a failure in meshing or writing leaves none behind.
    with contextlib.ExitStack() as stack:
        if vdb_path is not None:
            tmp_vdb = stack.enter_context(atomic_output(vdb_path))
            write_vdb(surface, tmp_vdb, extra_grids=extra_grids or None)
            written.append(Path(vdb_path))
        if mesh_path is not None:
            tmp_mesh = stack.enter_context(atomic_output(mesh_path))
            write_mesh(mesh, tmp_mesh, attributes=vertex_values or None)
            written.append(Path(mesh_path))
    return written


def check_attributes(particles: Any, attributes: Any, *, vdb_path: Any, mesh_path: Any) -> list[str]:
    """Check a :func:`write_frame` attribute request before any work is done.

    Call it before a (long) reconstruction to fail early; :func:`write_frame` calls it
    again itself. Raises what :func:`write_frame` raises for bad requests.

    Returns
    -------
    names : the attribute names as stored in ``particles`` (aliases resolved, no repeats).
    """
    if isinstance(attributes, str):
        raise InputTypeError(
            f"attributes must be a sequence of names, not a str ({attributes!r}); use [{attributes!r}]"
        )
    names = list(attributes or ())
    if not names:
        return []
    if not all(isinstance(a, str) for a in names):
        raise InputTypeError(f"attributes must be names (str), got {names!r}")
    if particles is None:
        raise InputError(f"attributes {', '.join(names)} requested but no particles given (particles=ParticleData)")
    if not isinstance(particles, ParticleData):
        raise InputTypeError(
            f"particles must be a ParticleData (o3d_fluidsurf.formats.particle_files.read_particle_data), got {type(particles).__name__}"
        )
    where = str(particles.source) if particles.source is not None else "the particle data"
    resolved = list(dict.fromkeys(resolve_attribute(a, particles.attributes, where=where) for a in names))
    if mesh_path is not None and Path(mesh_path).suffix.lower() not in ATTRIBUTE_MESH_EXTENSIONS:
        raise InputError(
            f"mesh {mesh_path}: {Path(mesh_path).suffix or '(no extension)'} keeps no per-vertex attributes; "
            f"use one of {', '.join(ATTRIBUTE_MESH_EXTENSIONS)} to write {', '.join(resolved)}"
        )
    if vdb_path is not None:
        for k in resolved:
            a = particles.attributes[k]
            if a.dtype.kind != "f" or not (a.ndim == 1 or a.shape[1] == 3):
                shape = "scalar" if a.ndim == 1 else f"{a.shape[1]}-vector"
                raise InputError(
                    f"{where}: attribute {k!r} ({a.dtype} {shape}) cannot be a VDB grid: extra grids hold float "
                    "scalars (FloatGrid) or float 3-vectors (Vec3SGrid)"
                )
    names_in_vdb = [vdb_grid_name(k) for k in resolved]
    if vdb_path is not None and ("surface" in names_in_vdb or len(set(names_in_vdb)) < len(names_in_vdb)):
        raise InputError(f"attributes {', '.join(resolved)} give clashing VDB grid names {', '.join(names_in_vdb)}")
    return resolved
