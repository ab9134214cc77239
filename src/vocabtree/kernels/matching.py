"""Feature matching for verification: ratio-tested matches within the direct index's nodes,
guided matching along a fitted model, and the Hamming embedding's votes and twins.

Pure-NumPy twins of every kernel are in ``tests/reference.py``."""

from __future__ import annotations

import numba as nb
import numpy as np
from numba.extending import overload
from numba.np.numpy_support import as_dtype

from .distance import dist, margin_shifted, popcount64


@nb.njit(cache=True, nogil=True)
def match(qd, qorder, qnode, dd, dorder, dnode, ratio):
    """Descriptor matching restricted to features that share a tree node (DBoW2's direct index),
    by squared distance for float rows (give ``ratio`` squared), Hamming for uint8 rows.

    ``qorder``/``dorder`` sort each side by node (``qnode``/``dnode``, given in that order).

    A pair (i, j) is kept when j is i's nearest feature of the same node, i is j's nearest,
    and the nearest is closer than ``ratio`` times the second nearest (Lowe's test, within the
    node). Returns query and database feature indices, by query node then query order.
    """
    nq, nd = len(qorder), len(dorder)
    best_q = np.full(nd, -1, np.int64)  # per database feature: nearest query feature
    best_qd = np.full(nd, np.inf, np.float32)
    cand = np.full(nq, -1, np.int64)  # per query feature: its ratio-tested nearest
    a = 0
    b = 0
    while a < nq and b < nd:
        if qnode[a] < dnode[b]:
            a += 1
            continue
        if qnode[a] > dnode[b]:
            b += 1
            continue
        node = qnode[a]
        a1 = a
        while a1 < nq and qnode[a1] == node:
            a1 += 1
        b1 = b
        while b1 < nd and dnode[b1] == node:
            b1 += 1
        for x in range(a, a1):
            i = qorder[x]
            d1 = np.float32(np.inf)
            d2 = np.float32(np.inf)
            j1 = -1
            for y in range(b, b1):
                j = dorder[y]
                d = np.float32(dist(qd, i, dd, j))
                if d < d1 or (d == d1 and j < j1):
                    d2 = d1
                    d1 = d
                    j1 = j
                elif d < d2:
                    d2 = d
                if d < best_qd[y] or (d == best_qd[y] and i < best_q[y]):
                    best_qd[y] = d
                    best_q[y] = i
            if j1 >= 0 and d1 < ratio * d2:
                cand[x] = j1
        a, b = a1, b1
    # mutual check: j's nearest query feature must be i
    pos = np.empty(nd, np.int64)
    for y in range(nd):
        pos[dorder[y]] = y
    n = 0
    qi = np.empty(nq, np.int64)
    di = np.empty(nq, np.int64)
    for x in range(nq):
        j = cand[x]
        if j >= 0 and best_q[pos[j]] == qorder[x]:
            qi[n] = qorder[x]
            di[n] = j
            n += 1
    return qi[:n], di[:n]


@nb.njit(cache=True, nogil=True, fastmath=True)
def project(x, m):
    """``x @ m.T`` (float32 rows) on the calling thread. NumPy's matrix product would run on
    OpenBLAS's threads, which then keep spinning for about 0.1 s and take the cores from the
    next stage: on 2 cores the verification after the Hamming embedding took 70 ms instead of 33
    (docs/tuning.md)."""
    out = np.empty((x.shape[0], m.shape[0]), np.float32)
    for i in range(x.shape[0]):
        for k in range(m.shape[0]):
            s = np.float32(0.0)
            for j in range(x.shape[1]):
                s += x[i, j] * m[k, j]
            out[i, k] = s
    return out


@nb.njit(cache=True, nogil=True)
def hamming_votes(qstart, qbits, drow, dbits, doffsets, weight, by_distance):
    """Hamming embedding votes of a query into images. The query's features are grouped by
    node row (``qbits[qstart[r]:qstart[r + 1]]`` are row r's); features ``doffsets[k]:doffsets[k
    + 1]`` of ``drow``/``dbits`` are image k's, in any order. Every pair of a query and an image
    feature in one row adds ``weight[row] * by_distance[h]`` (h: the Hamming distance of their
    64-bit signatures; ``by_distance`` holds 0 beyond the largest distance that matches).
    Returns the sum of each image (float64)."""
    out = np.zeros(len(doffsets) - 1, np.float64)
    for k in range(len(doffsets) - 1):
        total = 0.0
        for b in range(doffsets[k], doffsets[k + 1]):
            r = drow[b]
            s = 0.0
            for a in range(qstart[r], qstart[r + 1]):
                s += by_distance[popcount64(qbits[a] ^ dbits[b])]
            total += weight[r] * s
        out[k] = total
    return out


@nb.njit(cache=True, nogil=True)
def row_sums(weight, rows, values, offsets):
    """For each image k, the sum of ``weight[rows[p]] * values[p]`` over its features ``p`` in
    ``offsets[k]:offsets[k + 1]``, in feature order (float64): an image's own embedding kernel
    sum ``K(d, d)`` from its features' rows and twins."""
    out = np.zeros(len(offsets) - 1, np.float64)
    for k in range(len(offsets) - 1):
        total = 0.0
        for p in range(offsets[k], offsets[k + 1]):
            total += weight[rows[p]] * np.float64(values[p])
        out[k] = total
    return out


@nb.njit(cache=True, nogil=True)
def hamming_twins(nodes, bits, by_distance):
    """For features sorted by node, each one's ``by_distance`` sum over the features of its node,
    itself included (float32)."""
    n = len(nodes)
    out = np.zeros(n, np.float32)
    i = 0
    while i < n:
        j = i
        while j < n and nodes[j] == nodes[i]:
            j += 1
        for a in range(i, j):
            s = 0.0
            for b in range(i, j):
                s += by_distance[popcount64(bits[a] ^ bits[b])]
            out[a] = s
        i = j
    return out


def _guided_distance(qd, i, dd, j, rq, off, t, shifted):
    """The descriptor distance guided matching compares: :func:`margin_shifted` around centre
    ``off[t]`` when ``shifted`` (codes ``dd``), else :func:`dist`."""
    if shifted:
        return margin_shifted(rq, i, off, t, dd, j)
    return np.float32(dist(qd, i, dd, j))


@overload(_guided_distance, jit_options={"fastmath": True})
def _guided_distance_for(qd, i, dd, j, rq, off, t, shifted):
    if as_dtype(dd.dtype) == np.uint64:  # codes: around their own centres, or as :func:`dist` has it
        return lambda qd, i, dd, j, rq, off, t, shifted: (
            margin_shifted(rq, i, off, t, dd, j) if shifted else np.float32(dist(qd, i, dd, j)))
    return lambda qd, i, dd, j, rq, off, t, shifted: np.float32(dist(qd, i, dd, j))


@nb.njit(cache=True, nogil=True)
def guided_match(proj, dxy, by_x, radius, qd, qnode, dd, dnode, same_node, ratio, rq, off, rows, shifted):
    """Matches guided by a model: query feature ``i`` (``proj[i]``, its position mapped into the
    candidate; NaN: none) is paired with the nearest by descriptor (:func:`dist`; with ``shifted``
    :func:`margin_shifted` of the rotated ``rq`` to the codes ``dd``, feature ``j`` around centre
    ``off[rows[j]]``)
    of the candidate's features within ``radius`` of it (``dxy``; ``by_x`` orders them by x), of
    its own node when ``same_node``, if that is closer than ``ratio`` times the second nearest
    there (a lone one passes); each candidate feature keeps its nearest such query feature.
    Returns query and candidate feature indices, in query order."""
    nq, nd = proj.shape[0], by_x.shape[0]
    xs = np.empty(nd)
    for t in range(nd):
        xs[t] = dxy[by_x[t], 0]
    r2 = radius * radius
    pick = np.full(nq, -1, np.int64)
    pick_d = np.full(nq, np.inf, np.float32)
    for i in range(nq):
        px, py = proj[i, 0], proj[i, 1]
        if not (np.isfinite(px) and np.isfinite(py)):
            continue
        lo = np.searchsorted(xs, px - radius)
        best, second, arg = np.float32(np.inf), np.float32(np.inf), -1
        t = lo
        while t < nd and xs[t] <= px + radius:
            j = by_x[t]
            t += 1
            dx, dy = dxy[j, 0] - px, dxy[j, 1] - py
            if dx * dx + dy * dy > r2 or (same_node and qnode[i] != dnode[j]):
                continue
            e = _guided_distance(qd, i, dd, j, rq, off, rows[j], shifted)
            if e < best:
                second, best, arg = best, e, j
            elif e < second:
                second = e
        if arg >= 0 and (not np.isfinite(second) or best < ratio * second):
            pick[i], pick_d[i] = arg, best
    owner = np.full(dxy.shape[0], -1, np.int64)
    for i in range(nq):
        j = pick[i]
        if j >= 0 and (owner[j] < 0 or pick_d[i] < pick_d[owner[j]]):
            owner[j] = i
    n = 0
    for i in range(nq):
        if pick[i] >= 0 and owner[pick[i]] == i:
            n += 1
    qi, di = np.empty(n, np.int64), np.empty(n, np.int64)
    n = 0
    for i in range(nq):
        if pick[i] >= 0 and owner[pick[i]] == i:
            qi[n], di[n] = i, pick[i]
            n += 1
    return qi, di

