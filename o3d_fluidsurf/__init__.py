"""o3d_fluidsurf — smooth, temporally coherent surfaces from fluid particles.

>>> import o3d_fluidsurf as fs
>>> surface = fs.reconstruct(pcd)            # open3d PointCloud or (N, 3) array
>>> surface.to_vdb("surface.vdb")            # OpenVDB level set for renderers
>>> mesh = surface.to_mesh()                 # open3d.geometry.TriangleMesh

``import o3d_fluidsurf`` is cheap: the public names below are imported on first use
(PEP 562 module ``__getattr__``), so torch, Open3D and OpenVDB load only when a name
that needs them is touched (the command line's ``--help`` starts in well under 0.3 s).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from o3d_fluidsurf._version import __version__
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

if TYPE_CHECKING:  # pragma: no cover
    from o3d_fluidsurf.engine.reconstruct import reconstruct
    from o3d_fluidsurf.formats.frame import write_frame
    from o3d_fluidsurf.formats.particle_files import read_particle_data, read_particles
    from o3d_fluidsurf.model.checkpoints import load_checkpoint, load_model, save_checkpoint
    from o3d_fluidsurf.model.network import FluidSDFNet
    from o3d_fluidsurf.model.one_pass import OnePassSDFNet
    from o3d_fluidsurf.ops.mesh_options import MeshCheck, MeshOptions, check_mesh
    from o3d_fluidsurf.params import ReconstructionParams
    from o3d_fluidsurf.sequence.run import reconstruct_sequence
    from o3d_fluidsurf.structures.particles import ParticleData, suggest_voxel_size
    from o3d_fluidsurf.surface import FluidSurface

#: public name → the module that defines it (imported on first access)
_LAZY = {
    "reconstruct": "o3d_fluidsurf.engine.reconstruct",
    "reconstruct_sequence": "o3d_fluidsurf.sequence.run",
    "suggest_voxel_size": "o3d_fluidsurf.structures.particles",
    "ParticleData": "o3d_fluidsurf.structures.particles",
    "ReconstructionParams": "o3d_fluidsurf.params",
    "FluidSurface": "o3d_fluidsurf.surface",
    "MeshOptions": "o3d_fluidsurf.ops.mesh_options",
    "MeshCheck": "o3d_fluidsurf.ops.mesh_options",
    "check_mesh": "o3d_fluidsurf.ops.mesh_options",
    "read_particles": "o3d_fluidsurf.formats.particle_files",
    "read_particle_data": "o3d_fluidsurf.formats.particle_files",
    "write_frame": "o3d_fluidsurf.formats.frame",
    "FluidSDFNet": "o3d_fluidsurf.model.network",
    "OnePassSDFNet": "o3d_fluidsurf.model.one_pass",
    "load_model": "o3d_fluidsurf.model.checkpoints",
    "load_checkpoint": "o3d_fluidsurf.model.checkpoints",
    "save_checkpoint": "o3d_fluidsurf.model.checkpoints",
}

__all__ = [
    "reconstruct",
    "reconstruct_sequence",
    "suggest_voxel_size",
    "ReconstructionParams",
    "FluidSurface",
    "MeshOptions",
    "MeshCheck",
    "check_mesh",
    "ParticleData",
    "read_particles",
    "read_particle_data",
    "write_frame",
    "FluidSDFNet",
    "OnePassSDFNet",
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


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'o3d_fluidsurf' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
