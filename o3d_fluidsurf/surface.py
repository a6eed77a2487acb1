"""The result object of :func:`o3d_fluidsurf.reconstruct`: a level set that writes itself out."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from o3d_fluidsurf.errors import InputTypeError
from o3d_fluidsurf.formats.mesh_options import MeshOptions, apply_mesh_options
from o3d_fluidsurf.formats.meshing import extract_mesh
from o3d_fluidsurf.formats.vdb import write_vdb
from o3d_fluidsurf.formats.vdb_read import read_vdb
from o3d_fluidsurf.kernels.memory import small_pages
from o3d_fluidsurf.structures.level_set import DENSE_LIMIT, LevelSet

if TYPE_CHECKING:  # pragma: no cover
    import open3d as o3d

__all__ = ["FluidSurface", "DENSE_LIMIT"]


@dataclass(repr=False)
class FluidSurface(LevelSet):
    """A narrow-band SDF φ (negative inside) with its outputs: OpenVDB and a triangle mesh.

    The data and queries (``grid``, ``voxel_size``, ``origin_index``, ``band``, ``stats``,
    ``sample``, ``gradient``, ``normals``, ``bounds``, ``to_dense``, ``from_dense``) are
    :class:`~o3d_fluidsurf.structures.level_set.LevelSet`'s; see there for shapes and units.
    """

    @classmethod
    def from_vdb(cls, path: str | os.PathLike[str], name: str | None = None) -> "FluidSurface":
        """Read a level set from an OpenVDB file (ours or any float level set)."""
        level = read_vdb(path, name=name)
        return cls(level.grid, level.voxel_size, level.origin_index, level.band, level.stats)

    # ----------------------------------------------------------------- outputs
    def to_vdb(self, path: str | os.PathLike[str], name: str = "surface") -> None:
        """Write an OpenVDB level set (docs/method.md §7), atomically."""
        write_vdb(self, path, name=name)

    def to_mesh(
        self, iso: float | None = None, clean: bool = True, *, options: MeshOptions | None = None
    ) -> "o3d.geometry.TriangleMesh":
        """Marching cubes of the ``iso`` level over the band → welded, outward-facing mesh.

        Parameters
        ----------
        iso : float or None, world units, the level to mesh (default ``options.iso``, 0).
        clean : bool, see :func:`o3d_fluidsurf.formats.meshing.extract_mesh`.
        options : MeshOptions or None: decimation, smoothing, a box cut, ∇φ normals and
            checks (:func:`o3d_fluidsurf.formats.mesh_options.apply_mesh_options`). What
            they did (triangle counts, the smoothing's volume change, the check) is in
            ``self.stats["mesh"]`` afterwards.

        Raises
        ------
        MeshError
            ``iso`` outside the band; the mesh AABB removes every triangle.
        """
        if options is not None and not isinstance(options, MeshOptions):
            raise InputTypeError(f"options must be a MeshOptions, got {type(options).__name__}")
        level = (options.iso if options is not None else 0.0) if iso is None else iso
        with small_pages():  # see there: fresh huge pages cost more than they save here
            mesh = extract_mesh(self, iso=level, clean=clean)
            if options is None:
                return mesh
            report: dict[str, Any] = {}
            mesh = apply_mesh_options(mesh, self, options, report)
            self.stats["mesh"] = report
            return mesh
