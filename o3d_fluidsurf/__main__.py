"""``python -m o3d_fluidsurf`` — the same as the ``o3d-fluidsurf`` command."""

from o3d_fluidsurf.cli import run

if __name__ == "__main__":
    run()
