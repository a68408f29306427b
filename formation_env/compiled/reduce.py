"""numpy's reductions with numpy's bits, compiled: row means and sums in numpy's pairwise order,
row maxima with numpy's NaN rule, and the vector env's action unpacking."""

from __future__ import annotations

import numpy as np

from .jit import _njit, available

PAIRWISE_BLOCK = 128
"""Up to this many terms numpy sums a contiguous axis without splitting it (the compiled period
scores the reward of formations with at most this many edges)."""



@_njit
def block_sum(x, n):
    """``x[:n].sum()`` for ``n <= PAIRWISE_BLOCK`` in numpy's order, so with numpy's bits:
    ``np.add.reduce`` along a contiguous axis of that length is ``0.0 +`` this (``pairwise_sum``
    in numpy's ``_core/src/umath/loops_utils.h.src``: a plain loop below 8 terms, else 8
    interleaved partial sums)."""
    if n < 8:
        res = -0.0
        for i in range(n):
            res += x[i]
        return res
    r0, r1, r2, r3, r4, r5, r6, r7 = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
    i = 8
    while i < n - n % 8:
        r0 += x[i]
        r1 += x[i + 1]
        r2 += x[i + 2]
        r3 += x[i + 3]
        r4 += x[i + 4]
        r5 += x[i + 5]
        r6 += x[i + 6]
        r7 += x[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += x[i]
        i += 1
    return res


@_njit
def row_mean(x):
    """``x.mean(axis=1)`` of a C-contiguous (B, K) float64 array, 1 <= K <= :data:`PAIRWISE_BLOCK`,
    with numpy's bits (``np.add.reduce`` of each row, :func:`block_sum`, divided by K) without
    numpy's per-row reduction overhead on short rows."""
    nb, nk = x.shape
    out = np.empty(nb)
    if nk < 8:  # block_sum's plain loop, written here (a call per row costs more than the sum)
        for b in range(nb):
            res = -0.0
            for k in range(nk):
                res += x[b, k]
            out[b] = (0.0 + res) / nk
        return out
    for b in range(nb):
        out[b] = (0.0 + block_sum(x[b], nk)) / nk
    return out


@_njit
def unpack_columns(a, flat, n):
    """``out = zeros((B, n, 3)); out.reshape(B, -1)[:, flat] = a`` for a (B, K) numeric array
    (the vector env's centralized actions, each entry converted to float64 as numpy does)."""
    nb, nc = a.shape
    out = np.zeros((nb, n * 3))
    for b in range(nb):
        for k in range(nc):
            out[b, flat[k]] = a[b, k]
    return out.reshape(nb, n, 3)


def mean_rows(x: np.ndarray) -> np.ndarray:
    """``x.mean(axis=1)`` of a (B, K) float64 array, by :func:`row_mean` where it applies (numba,
    1 <= K <= :data:`PAIRWISE_BLOCK`), else numpy: the same numbers either way."""
    if (available() and x.dtype == np.float64 and x.ndim == 2
            and 1 <= x.shape[1] <= PAIRWISE_BLOCK):
        return row_mean(np.ascontiguousarray(x))
    return x.mean(axis=1)


@_njit
def row_max_abs(x):
    """``np.abs(x).max(axis=1)`` of a (B, K) array, K >= 1, with numpy's numbers (NaN when a row
    holds a NaN) without numpy's per-row reduction overhead on short rows."""
    nb, nk = x.shape
    out = np.empty(nb)
    for b in range(nb):
        big = 0.0
        for k in range(nk):
            v = abs(x[b, k])
            if v != v:
                big = np.nan
                break
            if v > big:
                big = v
        out[b] = big
    return out


@_njit
def _max_abs(x, n):
    """``np.abs(x[:n]).max()`` with numpy's NaN rule (NaN when any entry is NaN)."""
    big = abs(x[0])
    nan_seen = big != big
    for i in range(1, n):
        v = abs(x[i])
        if v != v:
            nan_seen = True
        elif v > big:
            big = v
    return np.nan if nan_seen else big
