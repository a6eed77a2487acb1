"""The file extensions the readers and writers know: constants only, cheap to import (the CLI's ``--help``)."""

from __future__ import annotations

#: Extensions :func:`o3d_fluidsurf.formats.particle_files.read_particles` understands
#: (lower case, with the dot).
PARTICLE_EXTENSIONS = (".ply", ".xyz", ".npy", ".npz", ".vtk", ".vtu", ".json", ".bgeo", ".bgeo.gz")

#: Extensions :func:`o3d_fluidsurf.formats.mesh_files.write_mesh` writes: Open3D's
#: triangle-mesh writers, and meshio's legacy-VTK and VTU writers.
MESH_EXTENSIONS = (".ply", ".obj", ".stl", ".off", ".gltf", ".glb", ".vtk", ".vtu")

#: The mesh formats that keep per-vertex attributes (``write_mesh``'s ``attributes``).
ATTRIBUTE_MESH_EXTENSIONS = (".ply", ".vtk", ".vtu")

#: The mesh formats that keep vertex normals (``--normals``).
NORMAL_MESH_EXTENSIONS = (".ply", ".obj", ".vtk", ".vtu", ".gltf", ".glb")
