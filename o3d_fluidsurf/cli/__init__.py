"""The ``o3d-fluidsurf`` command line: :mod:`.main` the parser and its commands
(reconstruct, sequence, warmup), :mod:`.warmup` the kernel cache's warm-up."""

from o3d_fluidsurf.cli.main import DEBUG_ENV, build_parser, main, run

__all__ = ["DEBUG_ENV", "build_parser", "main", "run"]
