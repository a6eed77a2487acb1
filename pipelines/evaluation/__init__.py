"""Evaluation experiments of paper §4 (docs/method.md §10), one module each, over every registered method.

Every experiment module has ``CONFIGS`` (the parameters of the ``tiny``, ``quick`` and
``full`` sizes) and ``run(out_dir, size, methods=None, force=False) -> summary``, which
writes its raw numbers (CSV/JSON), a plot and pictures under ``out_dir/<experiment>/``
and reuses results already there that were made with the same configuration (resumable;
``force=True`` recomputes). ``pipelines/evaluation/report.py`` runs them all and writes the report
(``python -m pipelines.evaluation.report``). Run from the repository root (``training``
and ``pipelines`` are imported as top-level packages).
"""

from __future__ import annotations

__all__ = ["EXPERIMENTS"]

#: Experiment name → module name (in this package), in report order.
EXPERIMENTS: dict[str, str] = {
    "enright": "enright",
    "density": "density_sweep",
    "rigid": "rigid_motion",
    "merging": "merging",
    "sharp": "sharp_edges",
    "real": "real_frames",
}
