"""Scripts that sit above the library: examples, the evaluation suite, benchmarks, tools.

Run them as modules from the repository root, e.g. ``python -m pipelines.examples.demo``;
the library (``o3d_fluidsurf``) never imports this package.
"""
