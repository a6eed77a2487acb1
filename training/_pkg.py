"""The few library names training/ uses, from the package's new layout or its old one.

The package is being split into subpackages (``engine``, ``formats``, ``model``); while
both layouts exist in checkouts and in frozen copies that long background runs import,
training/ takes these names from here. Only an ``ImportError`` of the new layout's
module falls back; any other failure surfaces.
"""

from __future__ import annotations

try:
    from o3d_fluidsurf.engine.features import KERNEL_RADIUS, cell_features, particle_density
except ModuleNotFoundError:  # pre-split layout
    from o3d_fluidsurf.features import KERNEL_RADIUS, cell_features, particle_density  # type: ignore[no-redef]
try:
    from o3d_fluidsurf.formats.atomic import atomic_output
except ModuleNotFoundError:
    from o3d_fluidsurf.io import atomic_output  # type: ignore[no-redef]
try:
    from o3d_fluidsurf.model.checkpoints import load_checkpoint, save_checkpoint
    from o3d_fluidsurf.model.network import FluidSDFNet
except ModuleNotFoundError:
    from o3d_fluidsurf.network import FluidSDFNet, load_checkpoint, save_checkpoint  # type: ignore[no-redef]

__all__ = ["KERNEL_RADIUS", "cell_features", "particle_density", "atomic_output", "FluidSDFNet", "save_checkpoint", "load_checkpoint"]
