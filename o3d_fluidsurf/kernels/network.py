"""Compiled elementwise stages of the network (pooling, ReLU rows, conv0, the head's bias and tanh)."""

from __future__ import annotations

import numpy as np

from o3d_fluidsurf.kernels.runtime import njit

# Rational approximation of tanh on [-c, c] (odd degree-13 over even degree-6, the
# minimax fit Eigen uses for float32); |error| < 4e-7 against float64 tanh, tested.
_TANH_CLAMP = np.float32(7.90531110763549805)


_TA1, _TA3, _TA5, _TA7, _TA9, _TA11, _TA13 = (
    np.float32(v)
    for v in (
        4.89352455891786e-03,
        6.37261928875436e-04,
        1.48572235717979e-05,
        5.12229709037114e-08,
        -8.60467152213735e-11,
        2.00018790482477e-13,
        -2.76076847742355e-16,
    )
)


_TB0, _TB2, _TB4, _TB6 = (
    np.float32(v) for v in (4.89352518554385e-03, 2.26843463243900e-03, 1.18534705686654e-04, 1.19825839466702e-06)
)


def _tanh32_py(x):  # pragma: no cover - compiled below
    """tanh of a float32 by a rational approximation (branch-free: it vectorises)."""
    x = min(max(x, -_TANH_CLAMP), _TANH_CLAMP)
    x2 = x * x
    p = x2 * _TA13 + _TA11
    p = x2 * p + _TA9
    p = x2 * p + _TA7
    p = x2 * p + _TA5
    p = x2 * p + _TA3
    p = x2 * p + _TA1
    q = x2 * _TB6 + _TB4
    q = x2 * q + _TB2
    q = x2 * q + _TB0
    return x * p / q


def _bf16_to_f32_py(v):  # pragma: no cover - compiled below
    return np.int32(np.int32(v) << 16).view(np.float32)


def _f32_to_bf16_py(x):  # pragma: no cover - compiled below
    # round to nearest, ties to even (what torch's conversion does; no NaN here)
    b = np.float32(x).view(np.int32)
    b = b + (np.int32(0x7FFF) + ((b >> 16) & 1))
    return np.int16(b >> 16)


def _relu_max_pool_py(a, out):  # pragma: no cover - compiled below
    """``out = max(0, max of the 2×2×2 cells at stride 1)`` on integer views.

    a : (T, X, Y, Z, C) int16/int32, out : (T, X−1, Y−1, Z−1, C). Exact for the
    floats behind the integers (see ``network._relu_max_pool_2_stride_1``).
    """
    T, X, Y, Z, C = a.shape
    zero = a.dtype.type(0)
    tmp = np.empty((Z, C), a.dtype)
    for t in range(T):
        for i in range(X - 1):
            for j in range(Y - 1):
                for k in range(Z):
                    r0 = a[t, i, j, k]
                    r1 = a[t, i + 1, j, k]
                    r2 = a[t, i, j + 1, k]
                    r3 = a[t, i + 1, j + 1, k]
                    tr = tmp[k]
                    for c in range(C):
                        tr[c] = max(max(r0[c], r1[c]), max(r2[c], r3[c]))
                for k in range(Z - 1):
                    o = out[t, i, j, k]
                    t0 = tmp[k]
                    t1 = tmp[k + 1]
                    for c in range(C):
                        o[c] = max(max(t0[c], t1[c]), zero)
    return out


def _relu_rows_py(src, mask, out):  # pragma: no cover - compiled below
    """Pack the rows of ``src`` (M, C) that ``mask`` (M,) bool selects, ReLU'd, into ``out``
    (P, C) in order; ``out``'s rows past their count are zeroed. Integer views (as in
    :func:`_relu_max_pool_py`). An empty ``mask`` (shape (0,)) selects every row. → count."""
    m, c = src.shape
    every = mask.shape[0] == 0
    r = 0
    for i in range(m):
        if every or mask[i]:
            s = src[i]
            d = out[r]
            for k in range(c):
                v = s[k]
                d[k] = v if v > 0 else 0
            r += 1
    for i in range(r, out.shape[0]):
        d = out[i]
        for k in range(c):
            d[k] = 0
    return r


def _conv0_tap_relu_py(v0, v1, v2, v3, v4, v5, v6, v7, w, bias, c):  # pragma: no cover - compiled below
    """``relu(Σ_t v_t w[t, c] + bias[c])`` for conv0's eight taps (float32, summed in tap order)."""
    a = v0 * w[0, c]
    a += v1 * w[1, c]
    a += v2 * w[2, c]
    a += v3 * w[3, c]
    a += v4 * w[4, c]
    a += v5 * w[5, c]
    a += v6 * w[6, c]
    a += v7 * w[7, c]
    a += bias[c]
    return a if a > 0 else np.float32(0.0)


def _crop_mask_py(want, lo, s, mask):  # pragma: no cover - compiled below
    """``mask[s] = want[s]`` from offset ``lo[s]``: the crop's nodes to infer."""
    mx, my, mz = mask.shape[1], mask.shape[2], mask.shape[3]
    for x in range(mx):
        for y in range(my):
            src = want[s, lo[s, 0] + x, lo[s, 1] + y]
            dst = mask[s, x, y]
            for z in range(mz):
                dst[z] = src[lo[s, 2] + z]


def _conv0_relu_bf16_py(big, k, lo, want, w, bias, out, mask):  # pragma: no cover - compiled below
    """The network's first layer, ``relu(conv0)``, on crops of the feature boxes, in bfloat16.

    big : (S, E, E, E) float32 feature boxes; box ``s``'s crop starts at cell ``k + lo[s]``.
    want : (S, e, e, e) bool, the nodes to infer of each whole box.
    w : (8, C) float32, conv0's bfloat16 weights, taps in (dx, dy, dz) order; bias (C,) float32.
    out : (S, X, Y, Z, C) int16, bfloat16 bits channels-last (X = crop + 6: the crop's
        cells less one); mask : (S, X − 6, Y − 6, Z − 6) bool, the crop of ``want``.

    As oneDNN computes it: inputs rounded to bfloat16, products and sums in float32
    (here in tap order), the result rounded to bfloat16 (to nearest even). One pass
    instead of torch's conversion, oneDNN's convolution (1 input channel: a poor fit
    for AMX) and a ReLU pass.
    """
    ns = out.shape[0]
    X, Y, Z, C = out.shape[1], out.shape[2], out.shape[3], out.shape[4]
    row = np.empty((4, Z + 1), np.float32)
    for s in range(ns):
        x0, y0, z0 = k + lo[s, 0], k + lo[s, 1], k + lo[s, 2]
        for x in range(X):
            for y in range(Y):
                for q in range(4):
                    src = big[s, x0 + x + (q >> 1), y0 + y + (q & 1)]
                    dst = row[q]
                    for z in range(Z + 1):
                        dst[z] = _bf16_to_f32(_f32_to_bf16(src[z0 + z]))
                for z in range(Z):
                    v0, v1 = row[0, z], row[0, z + 1]
                    v2, v3 = row[1, z], row[1, z + 1]
                    v4, v5 = row[2, z], row[2, z + 1]
                    v6, v7 = row[3, z], row[3, z + 1]
                    o = out[s, x, y, z]
                    for c in range(C):
                        o[c] = _f32_to_bf16(_conv0_tap_relu(v0, v1, v2, v3, v4, v5, v6, v7, w, bias, c))
        _crop_mask(want, lo, s, mask)
    return out


def _bias_tanh_bf16_py(h, bias, out):  # pragma: no cover - compiled below
    """``out = bf16(tanh(h + bias))``: h, out (n, C) int16 views of bfloat16, bias (C,) float32."""
    n, C = h.shape
    for t in range(n):
        src = h[t]
        dst = out[t]
        for c in range(C):
            dst[c] = _f32_to_bf16(tanh32(_bf16_to_f32(src[c]) + bias[c]))
    return out


def _bias_tanh_dot_bf16_py(h, bias, w, b2, out):  # pragma: no cover - compiled below
    """``out = b2 + Σ_c w[c] tanh(h[:, c] + bias[c])``: h (n, C) int16 view of bfloat16, out (n,) float32."""
    n, C = h.shape
    for t in range(n):
        src = h[t]
        acc = np.float32(0.0)
        for c in range(C):
            acc += w[c] * tanh32(_bf16_to_f32(src[c]) + bias[c])
        out[t] = acc + b2
    return out


def _conv0_relu_f32_py(big, k, lo, want, w, bias, out, mask):  # pragma: no cover - compiled below
    """:func:`_conv0_relu_bf16_py` in float32: the same crops and layout, ``out`` (S, X, Y, Z, C)
    float32 channels-last; products and sums in float32, in tap order."""
    ns = out.shape[0]
    X, Y, Z, C = out.shape[1], out.shape[2], out.shape[3], out.shape[4]
    for s in range(ns):
        x0, y0, z0 = k + lo[s, 0], k + lo[s, 1], k + lo[s, 2]
        for x in range(X):
            for y in range(Y):
                r0 = big[s, x0 + x, y0 + y]
                r1 = big[s, x0 + x, y0 + y + 1]
                r2 = big[s, x0 + x + 1, y0 + y]
                r3 = big[s, x0 + x + 1, y0 + y + 1]
                for z in range(Z):
                    v0, v1 = r0[z0 + z], r0[z0 + z + 1]
                    v2, v3 = r1[z0 + z], r1[z0 + z + 1]
                    v4, v5 = r2[z0 + z], r2[z0 + z + 1]
                    v6, v7 = r3[z0 + z], r3[z0 + z + 1]
                    o = out[s, x, y, z]
                    for c in range(C):
                        o[c] = _conv0_tap_relu(v0, v1, v2, v3, v4, v5, v6, v7, w, bias, c)
        _crop_mask(want, lo, s, mask)
    return out


def _bias_tanh_f32_py(h, bias, out):  # pragma: no cover - compiled below
    """``out = tanh(h + bias)``: h, out (n, C) float32, bias (C,) float32."""
    n, C = h.shape
    for t in range(n):
        src = h[t]
        dst = out[t]
        for c in range(C):
            dst[c] = tanh32(src[c] + bias[c])
    return out


def _bias_tanh_dot_f32_py(h, bias, w, b2, out):  # pragma: no cover - compiled below
    """``out = b2 + Σ_c w[c] tanh(h[:, c] + bias[c])``: h (n, C) float32, out (n,) float32."""
    n, C = h.shape
    for t in range(n):
        src = h[t]
        acc = np.float32(0.0)
        for c in range(C):
            acc += w[c] * tanh32(src[c] + bias[c])
        out[t] = acc + b2
    return out


# error_model="numpy": no zero-division checks, which would keep the loops scalar;
# "contract": the polynomial's multiply-adds as FMAs (the loops are bound by the
# number of vector operations: ~0.4× the time)
tanh32 = njit(inline="always", error_model="numpy", fastmath={"contract"})(_tanh32_py)
_bf16_to_f32 = njit(inline="always")(_bf16_to_f32_py)
_f32_to_bf16 = njit(inline="always")(_f32_to_bf16_py)
# inlined as numba IR: each caller's fastmath flags apply (FMA in float32, none in bfloat16)
_conv0_tap_relu = njit(inline="always")(_conv0_tap_relu_py)
_crop_mask = njit(inline="always")(_crop_mask_py)
relu_max_pool = njit(cache=True, nogil=True, error_model="numpy")(_relu_max_pool_py)
relu_rows = njit(cache=True, nogil=True, error_model="numpy")(_relu_rows_py)
# no "contract": the products and sums rounded one by one, as in the AMX tiles
conv0_relu_bf16 = njit(cache=True, nogil=True, error_model="numpy")(_conv0_relu_bf16_py)
bias_tanh_bf16 = njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})(_bias_tanh_bf16_py)
# reassociation lets the dot product vectorise (its order is fixed by the build)
bias_tanh_dot_bf16 = njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})(
    _bias_tanh_dot_bf16_py
)
conv0_relu_f32 = njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})(_conv0_relu_f32_py)
bias_tanh_f32 = njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})(_bias_tanh_f32_py)
bias_tanh_dot_f32 = njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})(
    _bias_tanh_dot_f32_py
)
