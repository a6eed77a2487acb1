"""o3d_fluidsurf — smooth, temporally coherent surfaces from fluid particles.

>>> import o3d_fluidsurf as fs
>>> surface = fs.reconstruct(pcd)            # open3d PointCloud or (N, 3) array
>>> surface.to_vdb("surface.vdb")            # OpenVDB level set for renderers
>>> mesh = surface.to_mesh()                 # open3d.geometry.TriangleMesh
"""

from __future__ import annotations

from o3d_fluidsurf._version import __version__
from o3d_fluidsurf.engine.reconstruct import reconstruct
from o3d_fluidsurf.errors import (
    FluidSurfError,
    InputError,
    InputTypeError,
    MemoryBudgetError,
    MeshError,
    ModelError,
    ParticleFileError,
    VDBError,
)
from o3d_fluidsurf.model.checkpoints import load_checkpoint, load_model, save_checkpoint
from o3d_fluidsurf.model.network import FluidSDFNet
from o3d_fluidsurf.params import ReconstructionParams
from o3d_fluidsurf.sequence.run import reconstruct_sequence
from o3d_fluidsurf.structures.particles import suggest_voxel_size
from o3d_fluidsurf.surface import FluidSurface

__all__ = [
    "reconstruct",
    "reconstruct_sequence",
    "suggest_voxel_size",
    "ReconstructionParams",
    "FluidSurface",
    "FluidSDFNet",
    "load_model",
    "load_checkpoint",
    "save_checkpoint",
    "FluidSurfError",
    "InputError",
    "InputTypeError",
    "MemoryBudgetError",
    "MeshError",
    "ModelError",
    "ParticleFileError",
    "VDBError",
    "__version__",
]
