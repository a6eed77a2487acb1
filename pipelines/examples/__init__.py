"""Examples: the demo and Open3D chains built on the public API (``python -m pipelines.examples.<name>``)."""
