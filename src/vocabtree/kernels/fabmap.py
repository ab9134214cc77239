"""FAB-MAP's Chow-Liu tree: the maximum spanning tree of the words' mutual information (Prim).

Pure-NumPy twins of every kernel are in ``tests/reference.py``."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def chow_liu_tree(both, count, total, a, root):
    """Parent of each binary variable in its Chow-Liu tree: the maximum spanning tree of pairwise
    mutual information, by Prim's algorithm from ``root`` (parent -1; ties: lowest index).

    ``both``: co-occurrence counts (n x n), ``count``: each variable's count, over ``total``
    samples (integers); every cell of a pair's 2 x 2 table is smoothed by ``a``. Weights are
    computed when Prim needs them, from a table of (c + a) log(c + a): MI(i, j) = H(i) + H(j) -
    H(i, j), and only the joint entropy depends on the pair, so no logarithm is taken in the loop
    and no n x n matrix is made."""
    n = len(count)
    m = int(total)
    norm = total + 4.0 * a
    clog = np.empty(m + 1)
    for c in range(m + 1):
        clog[c] = (c + a) * np.log(c + a)
    h = np.empty(n)  # H(i) of the smoothed marginals, minus the constant log(norm) terms
    for i in range(n):
        p1 = (count[i] + 2.0 * a) / norm
        h[i] = -(p1 * np.log(p1) + (1.0 - p1) * np.log(1.0 - p1))
    parent = np.full(n, -1, dtype=np.int64)
    best = np.full(n, -np.inf)
    done = np.zeros(n, dtype=np.bool_)
    best[root] = 0.0
    for _ in range(n):
        u, top = -1, -np.inf
        for v in range(n):
            if not done[v] and (u < 0 or best[v] > top):
                u, top = v, best[v]
        done[u] = True
        cu = int(count[u])
        for v in range(n):
            if not done[v]:
                c11 = int(both[u, v])
                cv = int(count[v])
                joint = clog[c11] + clog[cu - c11] + clog[cv - c11] + clog[m - cu - cv + c11]
                w = h[u] + h[v] + joint / norm - np.log(norm)
                if w > best[v]:
                    best[v] = w
                    parent[v] = u
    parent[root] = -1
    return parent

