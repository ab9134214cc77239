"""Tree descent: each descriptor down the vocabulary tree, greedily (Nistér & Stewénius), as DBoW
does (its truncated distances, first child on ties), or with a beam of the best nodes a level.

Pure-NumPy twins of every kernel are in ``tests/reference.py``."""

from __future__ import annotations

import numba as nb
import numpy as np

from .distance import dist

#: Rows per parallel work item of the beam descent (its scratch arrays are allocated per item).
_BLOCK = 64


@nb.njit(cache=True, parallel=True)
def descend(x, centres, first_child, n_children, word_of):
    """Word id of each row of ``x`` by greedy descent of the tree (b comparisons per level)."""
    out = np.empty(x.shape[0], dtype=np.int32)
    for i in nb.prange(x.shape[0]):
        node = 0
        while n_children[node] > 0:
            c0 = first_child[node]
            best = c0
            bd = dist(x, i, centres, c0)
            for c in range(c0 + 1, c0 + n_children[node]):
                d = dist(x, i, centres, c)
                if d < bd:
                    bd = d
                    best = c
            node = best
        out[i] = word_of[node]
    return out


@nb.njit(cache=True)
def _sqdist_dbow(a, i, b, j):
    """DBoW3's float distance: float32 squared differences summed in float64, truncated to an
    integer (its fast ``transform`` keeps the distance in a uint64)."""
    s = 0.0
    for t in range(a.shape[1]):
        d = np.float32(a[i, t] - b[j, t])
        s += np.float32(d * d)
    return np.floor(s)


@nb.njit(cache=True, parallel=True)
def descend_dbow(x, centres, first_child, n_children, word_of):
    """:func:`descend` with DBoW3's float distance (no fastmath: the sum in DBoW3's order)."""
    out = np.empty(x.shape[0], dtype=np.int32)
    for i in nb.prange(x.shape[0]):
        node = 0
        while n_children[node] > 0:
            c0 = first_child[node]
            best = c0
            bd = _sqdist_dbow(x, i, centres, c0)
            for c in range(c0 + 1, c0 + n_children[node]):
                d = _sqdist_dbow(x, i, centres, c)
                if d < bd:
                    bd = d
                    best = c
            node = best
        out[i] = word_of[node]
    return out


@nb.njit(cache=True)
def _keep_best(cand, cd, nc, beam, front, fd):
    """Move the ``beam`` nearest candidates (ties: lower node id) into ``front``; returns how many."""
    nf = min(beam, nc)
    for a in range(nf):
        best = a
        for b in range(a + 1, nc):
            if cd[b] < cd[best] or (cd[b] == cd[best] and cand[b] < cand[best]):
                best = b
        cand[a], cand[best] = cand[best], cand[a]
        cd[a], cd[best] = cd[best], cd[a]
        front[a] = cand[a]
        fd[a] = cd[a]
    return nf


@nb.njit(cache=True)
def _nearest_in_front(front, fd, nf, word_of):
    best = 0
    for f in range(1, nf):
        if fd[f] < fd[best] or (fd[f] == fd[best] and front[f] < front[best]):
            best = f
    return word_of[front[best]]


@nb.njit(cache=True, parallel=True)
def descend_beam(x, centres, first_child, n_children, word_of, beam, max_children):
    """Beam search down the tree: the ``beam`` nearest nodes of each level are expanded and the
    nearest leaf reached wins; ``beam=1`` is :func:`descend`."""
    out = np.empty(x.shape[0], dtype=np.int32)
    n_blocks = (x.shape[0] + _BLOCK - 1) // _BLOCK
    for blk in nb.prange(n_blocks):
        # scratch space once per block of rows, not per row
        front = np.zeros(beam, np.int64)
        fd = np.zeros(beam, np.float32)
        cand = np.empty(beam * max_children, np.int64)
        cd = np.empty(beam * max_children, np.float32)
        for i in range(blk * _BLOCK, min(x.shape[0], (blk + 1) * _BLOCK)):
            front[0] = 0
            fd[0] = 0.0
            nf = 1
            while True:
                nc = 0
                internal = False
                for f in range(nf):
                    node = front[f]
                    if n_children[node] == 0:
                        cand[nc] = node
                        cd[nc] = fd[f]
                        nc += 1
                        continue
                    internal = True
                    for c in range(first_child[node], first_child[node] + n_children[node]):
                        cand[nc] = c
                        cd[nc] = dist(x, i, centres, c)
                        nc += 1
                if not internal:
                    break
                nf = _keep_best(cand, cd, nc, beam, front, fd)
            out[i] = _nearest_in_front(front, fd, nf, word_of)
    return out

