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

