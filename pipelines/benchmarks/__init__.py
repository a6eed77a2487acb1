"""Benchmarks of the stages against references: ours against splashsurf, per stage, mesh, neighbours."""
