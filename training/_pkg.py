"""The library names training/ uses, in one place (training/ sits above the library)."""

from __future__ import annotations

from o3d_fluidsurf.engine.features import KERNEL_RADIUS, cell_features, stagger_features
from o3d_fluidsurf.engine.neighbors import particle_density
from o3d_fluidsurf.formats.atomic import atomic_output
from o3d_fluidsurf.model.checkpoints import load_checkpoint, save_checkpoint
from o3d_fluidsurf.model.network import FluidSDFNet
from o3d_fluidsurf.model.one_pass import STAGGERS, OnePassSDFNet, interleave, stagger_channels

__all__ = [
    "KERNEL_RADIUS",
    "cell_features",
    "particle_density",
    "stagger_features",
    "STAGGERS",
    "OnePassSDFNet",
    "interleave",
    "stagger_channels",
    "atomic_output",
    "FluidSDFNet",
    "save_checkpoint",
    "load_checkpoint",
]
