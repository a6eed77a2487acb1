"""Sequences of frames: file-name patterns, executors (processes, Dask), the resumable run."""
