"""Sequence matching (SeqSLAM): the mean score along straight paths over the latest frames.

Pure-NumPy twins of every kernel are in ``tests/reference.py``."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def sequence_paths(history, speeds):
    """Mean, over the ``n`` rows of ``history`` (newest first, one column per reference frame), of
    each straight path: ``out[a, j]`` follows speed ``speeds[a]`` back from reference frame ``j``,
    row ``k`` read at frame ``floor(j - speeds[a] * k + 0.5)``; steps outside the reference add 0."""
    n, r = history.shape
    out = np.zeros((len(speeds), r))
    for a in range(len(speeds)):
        v = speeds[a]
        for j in range(r):
            total = 0.0
            for k in range(n):
                i = int(np.floor(j - v * k + 0.5))
                if 0 <= i < r:
                    total += history[k, i]
            out[a, j] = total / n
    return out


@nb.njit(cache=True)
def loop_paths(history, lengths, n_old, velocities):
    """A loop detector's sequence evidence: for every old frame ``j < n_old``, the best over
    ``velocities`` of the mean of ``history[t, round(j - v * t)]`` over its rows ``t`` (newest
    first; row ``t`` holds ``lengths[t]`` values; ``round`` to even, as ``np.rint``), ``-inf``
    when a step falls outside its row. Each path is summed in row order."""
    n = history.shape[0]
    best = np.full(n_old, -np.inf)
    for v in velocities:
        for j in range(n_old):
            total = 0.0
            ok = True
            for t in range(n):
                i = np.rint(j - v * t)
                if i < 0 or i >= lengths[t]:
                    ok = False
                    break
                total += history[t, int(i)]
            if ok:
                best[j] = max(best[j], total / n)
    return best
