"""Compiled kernels of the network stage: a job's labels gathered from its tiles, its values stored back."""

from __future__ import annotations

import numpy as np

from o3d_fluidsurf.kernels.pruning import INFER, INSIDE, OUTSIDE
from o3d_fluidsurf.kernels.runtime import njit


def _job_labels_py(labels, members, tile, a, b, c, step, deep):  # pragma: no cover - compiled below
    """Prune labels of the regions of one network job (see :func:`o3d_fluidsurf.engine.network_stage.run_job`).

    Region ``s`` is ``g³`` tiles ``members[s]`` (−1: absent, labelled outside); tile
    ``t`` contributes its nodes ``labels[t, a::step, b::step, c::step]``. Where ``deep``
    (the feature rule, same shape as the result; empty: none) holds, infer becomes
    inside. Returns (S, g·tile, g·tile, g·tile) int8.
    """
    ns, g = members.shape[0], members.shape[1]
    e = g * tile
    out = np.empty((ns, e, e, e), np.int8)
    use_deep = deep.shape[0] > 0
    for s in range(ns):
        for i in range(g):
            for j in range(g):
                for l in range(g):
                    t = members[s, i, j, l]
                    for x in range(tile):
                        for y in range(tile):
                            for z in range(tile):
                                X, Y, Z = i * tile + x, j * tile + y, l * tile + z
                                v = np.int8(OUTSIDE)
                                if t >= 0:
                                    v = labels[t, a + step * x, b + step * y, c + step * z]
                                    if v == INFER and use_deep and deep[s, X, Y, Z]:
                                        v = np.int8(INSIDE)
                                out[s, X, Y, Z] = v
    return out


def _job_store_py(labels, values, members, tile, a, b, c, step, sub_labels, phi, dx, band):  # pragma: no cover
    """Write one job's labels and values back into the tiles (the inverse of ``_job_labels_py``).

    ``phi`` holds ``φ/Δx`` of the infer nodes in C order over ``sub_labels`` (the order
    of ``np.nonzero``); it is scaled by ``dx`` and clamped to ``±band``; inside nodes
    get ``−band``, outside ones keep their value. Returns the number of infer nodes.
    """
    ns, g = members.shape[0], members.shape[1]
    e = g * tile
    n = 0
    for s in range(ns):
        for X in range(e):
            for Y in range(e):
                for Z in range(e):
                    v = sub_labels[s, X, Y, Z]
                    t = members[s, X // tile, Y // tile, Z // tile]
                    if t < 0:
                        continue
                    x, y, z = a + step * (X % tile), b + step * (Y % tile), c + step * (Z % tile)
                    labels[t, x, y, z] = v
                    if v == INFER:
                        f = phi[n] * dx
                        values[t, x, y, z] = -band if f < -band else (band if f > band else f)
                        n += 1
                    elif v == INSIDE:
                        values[t, x, y, z] = -band
    return n


# called from the network's worker threads: one thread each, no launch lock
job_labels = njit(cache=True, nogil=True)(_job_labels_py)
job_store = njit(cache=True, nogil=True)(_job_store_py)
