"""Training-data generation for the o3d_fluidsurf network (docs/method.md §9, paper §3.4).

Not part of the installed library: analytic shapes with exact signed distance functions
(:mod:`training.shapes`) and particle sampling of their volumes (:mod:`training.sampling`).
"""
