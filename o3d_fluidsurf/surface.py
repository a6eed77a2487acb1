"""The result object of :func:`o3d_fluidsurf.reconstruct`: a level set with one-line calls into the surface operations and the writers."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

from o3d_fluidsurf.formats.vdb import write_vdb
from o3d_fluidsurf.formats.vdb_read import read_vdb
from o3d_fluidsurf.ops.mesh_options import MeshOptions, mesh_level_set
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
        """Write an OpenVDB level set (docs/method.md §7), atomically: :func:`o3d_fluidsurf.formats.vdb.write_vdb`."""
        write_vdb(self, path, name=name)

    def to_mesh(
        self, iso: float | None = None, clean: bool = True, *, options: MeshOptions | None = None
    ) -> "o3d.geometry.TriangleMesh":
        """Marching cubes of the ``iso`` level over the band → welded, outward-facing mesh.

        :func:`o3d_fluidsurf.ops.mesh_options.mesh_level_set` (see there for the
        parameters; what ``options`` did is in ``self.stats["mesh"]`` afterwards).
        """
        return mesh_level_set(self, iso=iso, clean=clean, options=options)
