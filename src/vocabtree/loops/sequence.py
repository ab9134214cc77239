"""Sequence evidence (SeqSLAM, Milford & Wyeth 2012) and DBoW2's islands of candidate frames."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .. import kernels


def sequence_scores(history: Sequence[np.ndarray], n_old: int, length: int,
                    velocities: Sequence[float]) -> np.ndarray:
    """Mean z-score along each speed's path ending at every old frame (-inf: path too short).

    ``history`` holds the z-scored similarities of the latest frames, newest first; the path of
    speed ``v`` ending at old frame ``j`` steps back ``v`` old frames per new frame, over the last
    ``length`` frames. The best speed wins (:func:`~vocabtree.kernels.loop_paths`).
    """
    if len(history) < length:
        return np.full(n_old, -np.inf)
    rows = list(history)[:length]
    lengths = np.array([len(z) for z in rows], np.int64)
    packed = np.zeros((len(rows), max(int(lengths.max()), 1)))
    for t, z in enumerate(rows):
        packed[t, : len(z)] = z
    return kernels.loop_paths(packed, lengths, n_old, np.asarray(velocities, np.float64))


def best_island(values: np.ndarray, need: float, gap: int) -> tuple[int | None, float | None]:
    """DBoW2's islands: the candidates reaching ``need`` are grouped into runs of frames at most
    ``gap`` apart; the run with the largest sum wins, and its best frame is the match. Returns
    (match, its value), or (None, best value) when no candidate qualifies."""
    ok = np.nonzero(values >= need)[0]
    if not len(ok):
        best = float(values.max()) if len(values) and np.isfinite(values.max()) else None
        return None, best
    runs = np.split(ok, np.nonzero(np.diff(ok) > gap + 1)[0] + 1)
    run = max(runs, key=lambda r: (float(values[r].sum()), -int(r[0])))
    match = int(run[np.argmax(values[run])])
    return match, float(values[match])
