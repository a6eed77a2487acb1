"""Band skipping: infer the coarse stagger first, skip the fine nodes that cannot lie in the band.

With doubling, a fine node of stagger ``a ∈ {0, 1}³`` lies at distance
``d_a = |a|^½ · Δx/2`` from each of the ``2^|a|`` coarse nodes at the corners of its
coarse cell. If the network's φ is L-Lipschitz (``|φ(p) − φ(q)| ≤ L |p − q|``), a corner
with ``φ ≥ band + L·d_a`` puts the fine node at ``φ ≥ band``: it would be clamped to
``+band`` anyway (likewise ``−band``). A node is skipped only when every corner is an
inferred coarse node beyond that threshold with the same sign; a corner that was pruned,
or lies in a tile that is not there, counts as unknown and the node is inferred.

L is measured (``docs/performance.md``, "Band skipping") and applied with a safety factor
(:attr:`~o3d_fluidsurf.params.ReconstructionParams.band_skip_lipschitz`). A check after
inference is the fallback: a skipped node with an inferred face neighbour (Δx/2 away)
whose value says the node could be inside the band is recomputed.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from o3d_fluidsurf.engine.infer import STAGGERS, Inference, Inferred, Skipped
from o3d_fluidsurf.engine.pruning import INFER, INSIDE, OUTSIDE, stagger_flags
from o3d_fluidsurf.structures.blocks import pack_keys

__all__ = ["infer_band_skipping", "coarse_halo", "skip_stagger", "suspects", "threshold"]

#: At most this many rounds of the fallback (each recomputes the suspects and checks
#: their neighbours again).
FALLBACK_ROUNDS = 8


def infer_band_skipping(inference: Inference, infer_any: np.ndarray) -> Inferred:
    """The inference stage with band skipping (doubling only).

    Stagger (0, 0, 0) first, clamped to a wider band so that its values tell how far
    beyond the band they are; then the other seven staggers without the nodes whose
    coarse corners are all beyond ``band + L·d``; then the coarse values are clamped to
    the band (the same values as clamping them at once); last, the fallback: skipped
    nodes that an inferred neighbour's value puts possibly inside the band are
    recomputed, until none is left.

    infer_any : (T, 2, 2, 2) bool, the pruning stage's flags per tile and stagger.
    """
    inf, p, dx, band = inference, inference.params, inference.dx, inference.band
    labels, values = inf.labels, inf.values
    compiled = inf.network.compiled
    lip = p.band_skip_lipschitz
    wide = float(np.float32(band + lip * dx))  # ≥ every stagger's threshold
    counts = inf.run([inf.stagger_tasks((0, 0, 0), infer_any[:, 0, 0, 0], band=wide)])
    others = list(STAGGERS[1:])
    cv = values[:, ::2, ::2, ::2]
    nearest = min(threshold(abc, band, lip, dx) for abc in others)
    if not (np.abs(cv) >= np.float32(nearest)).any():
        # no coarse value reaches a threshold (the usual case at the default band):
        # nothing can be skipped, so the other staggers run as without band skipping
        np.clip(cv, np.float32(-band), np.float32(band), out=cv)
        return Inferred(counts + inf.run_staggers(others, infer_any), Skipped(0, 0, 0))
    halo = coarse_halo(inf.tiles, values, labels)
    skipped = np.zeros(labels.shape, np.bool_)
    inside = outside = 0
    for abc in others:
        out_, in_ = skip_stagger(halo, abc, labels, values, band, threshold(abc, band, lip, dx))
        a, b, c = abc
        skipped[:, a::2, b::2, c::2] = out_ | in_
        outside += int(out_.sum())
        inside += int(in_.sum())
    del halo
    counts += inf.run_staggers(others, stagger_flags(labels, INFER, compiled=compiled))
    np.clip(cv, np.float32(-band), np.float32(band), out=cv)
    fallback = 0
    limit = float(np.float32(band) - np.float32(lip * 0.5 * dx))
    for _ in range(FALLBACK_ROUNDS):
        redo = suspects(values, labels, skipped, limit)
        n_redo = int(redo.sum())
        if n_redo == 0:
            break
        fallback += n_redo
        n_out = int((redo & (labels == OUTSIDE)).sum())
        outside -= n_out
        inside -= n_redo - n_out
        fb_labels = np.where(redo, np.int8(INFER), np.int8(OUTSIDE))
        fb_values = np.full(values.shape, np.float32(band))
        fb_need = stagger_flags(fb_labels, INFER, compiled=compiled)
        counts += inf.run(
            [
                inf.stagger_tasks(abc, fb_need[:, abc[0], abc[1], abc[2]], labels=fb_labels, values=fb_values)
                for abc in others
            ]
        )
        labels[redo] = fb_labels[redo]
        values[redo] = fb_values[redo]
        skipped &= ~redo
    return Inferred(counts, Skipped(inside, outside, fallback))


def threshold(abc: tuple[int, int, int], band: float, lipschitz: float, dx: float) -> float:
    """``band + L · d_a`` (world units): the corner value beyond which stagger ``abc``'s node is out of the band."""
    return float(band + lipschitz * math.sqrt(sum(abc)) * 0.5 * dx)


def coarse_halo(tiles: np.ndarray, values: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """The coarse nodes' φ per tile with a +1 halo from the neighbouring tiles: (T, t+1, t+1, t+1) float32.

    tiles : (T, 3) int64; values, labels : (T, 2t, 2t, 2t), all staggers (only stagger
    (0, 0, 0) is read). Nodes not inferred, and the halo of missing tiles, are 0 (never
    beyond a threshold: unknown).
    """
    cv = values[:, ::2, ::2, ::2]
    own = np.where(labels[:, ::2, ::2, ::2] == INFER, cv, np.float32(0))
    n, t = own.shape[0], own.shape[1]
    ext = np.zeros((n, t + 1, t + 1, t + 1), np.float32)
    ext[:, :t, :t, :t] = own
    keys = pack_keys(tiles)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    for d in itertools.product((0, 1), repeat=3):
        if d == (0, 0, 0):
            continue
        want = pack_keys(tiles + np.asarray(d, np.int64))
        pos = np.minimum(np.searchsorted(sorted_keys, want), len(sorted_keys) - 1)
        found = np.flatnonzero(sorted_keys[pos] == want)
        if found.size == 0:
            continue
        src_idx = order[pos[found]]
        dst = tuple(slice(t, t + 1) if dk else slice(0, t) for dk in d)
        src = tuple(slice(0, 1) if dk else slice(0, t) for dk in d)
        ext[(found,) + dst] = own[(src_idx,) + src]
    return ext


def skip_stagger(
    halo: np.ndarray, abc: tuple[int, int, int], labels: np.ndarray, values: np.ndarray, band: float, limit: float
) -> tuple[np.ndarray, np.ndarray]:
    """Relabel stagger ``abc``'s INFER nodes whose corners are all beyond ``±limit``: OUTSIDE at
    ``+band`` or INSIDE at ``−band`` (in place). Returns the (T, t, t, t) masks of the nodes
    skipped outside and inside."""
    t = halo.shape[1] - 1
    lo = hi = None
    for d in itertools.product(*[(0, 1) if a else (0,) for a in abc]):
        v = halo[:, d[0] : d[0] + t, d[1] : d[1] + t, d[2] : d[2] + t]
        lo = v if lo is None else np.minimum(lo, v)
        hi = v if hi is None else np.maximum(hi, v)
    assert lo is not None and hi is not None
    a, b, c = abc
    lv = labels[:, a::2, b::2, c::2]
    vv = values[:, a::2, b::2, c::2]
    infer = lv == INFER
    out = infer & (lo >= np.float32(limit))
    ins = infer & (hi <= np.float32(-limit))
    lv[out] = OUTSIDE
    vv[out] = np.float32(band)
    lv[ins] = INSIDE
    vv[ins] = np.float32(-band)
    return out, ins


def suspects(values: np.ndarray, labels: np.ndarray, skipped: np.ndarray, limit: float) -> np.ndarray:
    """Skipped nodes (``skipped`` (T, E, E, E) bool) with an inferred face neighbour in the tile
    (Δx/2 away, any stagger) whose φ, signed by the skipped node's side, is below ``limit``
    (world units: ``band − L·Δx/2``): the Lipschitz bound no longer places them outside the band."""
    flag = np.zeros(skipped.shape, np.bool_)
    rows = np.flatnonzero(skipped.reshape(len(skipped), -1).any(axis=1))  # only tiles with skipped nodes
    if rows.size == 0:
        return flag
    values, skipped = values[rows], skipped[rows]
    side = np.sign(values)
    inferred = labels[rows] == INFER
    sub = np.zeros(skipped.shape, np.bool_)
    e = values.shape[1]
    for axis in (1, 2, 3):
        for shift in (1, -1):
            here = [slice(None)] * 4
            there = [slice(None)] * 4
            here[axis] = slice(0, e - 1) if shift == 1 else slice(1, e)
            there[axis] = slice(1, e) if shift == 1 else slice(0, e - 1)
            h, n = tuple(here), tuple(there)
            sub[h] |= skipped[h] & inferred[n] & (side[h] * values[n] < np.float32(limit))
    flag[rows] = sub
    return flag
