"""Data every stage passes on: block grids, particles, the level set. Imports nothing above :mod:`~o3d_fluidsurf.kernels`."""
