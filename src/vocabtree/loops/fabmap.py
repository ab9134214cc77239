"""FAB-MAP (Cummins & Newman, IJRR 2008; FAB-MAP 2.0, IJRR 2011) over the vocabulary tree.

A frame is a binary observation ``z`` over FAB-MAP's words (tree nodes at one level, see
:class:`FabMapWords`). Training frames give each word's frequency and a **Chow-Liu tree**: the
maximum spanning tree of the words' pairwise mutual information, so that each word is modelled
given one parent word (co-occurring words, such as those of a repeated texture, stop counting as
independent evidence). A **detector model** ``p(z=1 | e=1)``, ``p(z=1 | e=0)`` separates what is
in a place (``e``) from what was detected (``z``). For a place seen once as ``Z_L``:

``log p(Z | L) = sum_q log sum_e p(e_q = e | Z_L) p(z_q | e_q = e, z_parent(q))``

with FAB-MAP's combination of detector model and Chow-Liu conditional in ``p(z_q | e_q, z_p)``.
The term of word ``q`` depends on the place only through whether the place saw ``q``, so it splits
into a part shared by all places and a difference over the words each place saw: FAB-MAP 2.0's
inverted-index evaluation, whose cost is the places' observations, not places x words. The new
place is the average place (mean field: ``p(e_q) =`` the training frequency) or the mean over the
training frames as sampled places. A motion prior moves the last frame's belief one place on.
"""

from __future__ import annotations

import numpy as np

from .. import kernels
from ..config import FabMapConfig
from ..errors import ParameterError
from ..vocab import Vocabulary


class FabMapWords:
    """FAB-MAP's words: the tree's nodes at the deepest level with at most ``max_words`` of them
    (a leaf above that level stands for itself)."""

    def __init__(self, vocabulary: Vocabulary, max_words: int) -> None:
        self.vocabulary = vocabulary
        leaf = vocabulary.n_children == 0
        level = vocabulary.level.astype(np.int64)
        target = 1
        for lv in range(1, vocabulary.depth + 1):
            if int(((level == lv) | (leaf & (level < lv) & (level > 0))).sum()) <= max_words:
                target = lv
        self.level = target
        self.levels_up = vocabulary.depth - target
        nodes = np.flatnonzero((level == target) | (leaf & (level < target) & (level > 0)))
        self.index = np.full(vocabulary.n_nodes, -1, dtype=np.int64)
        self.index[nodes] = np.arange(len(nodes))
        self.n = len(nodes)

    def observe(self, words: np.ndarray) -> np.ndarray:
        """The sorted distinct FAB-MAP words seen among features of these leaf ``words``."""
        return np.unique(self.index[self.vocabulary.nodes_at(words, self.levels_up)])


def chow_liu(observations: list[np.ndarray], n: int, smoothing: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(parent, p(z=1), p(z=1 | parent seen), p(z=1 | parent not seen)) of ``n`` words from
    training observations (arrays of word indices); the root (the most frequent word) has
    parent -1 and its marginal as both conditionals. Frequencies get ``smoothing`` pseudo-counts."""
    if len(observations) < 2:
        raise ParameterError("FAB-MAP needs at least 2 training frames")
    x = np.zeros((len(observations), n), np.float32)
    for i, o in enumerate(observations):
        x[i, o] = 1.0
    total, a = float(len(observations)), smoothing
    count = x.sum(axis=0).astype(np.float64)
    both = x.T @ x  # co-occurrence counts (exact in float32 below 2**24 frames)
    root = int(np.argmax(count))
    parent = kernels.chow_liu_tree(both, count, total, a, root)
    marginal = (count + a) / (total + 2 * a)
    p = np.maximum(parent, 0)
    joint = both[np.arange(n), p].astype(np.float64)
    seen = (joint + a) / (count[p] + 2 * a)
    unseen = (count - joint + a) / (total - count[p] + 2 * a)
    seen[root], unseen[root] = marginal[root], marginal[root]
    return parent, marginal, seen, unseen


class FabMap:
    """A trained FAB-MAP model and its map of places (one per frame added)."""

    def __init__(self, words: FabMapWords, training: list[np.ndarray], config: FabMapConfig) -> None:
        self.words, self.config = words, config
        self.parent, self.marginal, self.seen, self.unseen = chow_liu(training, words.n, config.smoothing)
        self.training = training
        self._train_words = np.concatenate(training).astype(np.int64)  # the samples, flat, once
        self._train_of = np.repeat(np.arange(len(training)), [len(o) for o in training])
        self._words = np.zeros(1024, np.int64)  # the places' observations, flat (grown by doubling)
        self._place_of = np.zeros(1024, np.int64)
        self._offsets = [0]
        self._belief: np.ndarray | None = None  # last posterior over places (new place excluded)
        self._belief_new = 1.0

    def __len__(self) -> int:
        return len(self._offsets) - 1

    def terms(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per word, for an observation ``z`` (bool): the log-likelihood term of a place that did
        not see the word, of one that did, and of the average place."""
        cfg, m = self.config, self.marginal
        zp = np.where(self.parent >= 0, z[np.maximum(self.parent, 0)], False)
        cond = np.where(zp, self.seen, self.unseen)  # p(z_q = 1 | z_parent)
        p_obs = np.where(z, m, 1 - m)  # p(z_q), the observed value
        c_obs = np.where(z, cond, 1 - cond)  # p(z_q | z_parent)

        def given(e_detect: float) -> np.ndarray:  # p(z_q | e_q, z_parent), FAB-MAP's combination
            d_obs = np.where(z, e_detect, 1 - e_detect)
            alpha = p_obs * (1 - d_obs) * (1 - c_obs)
            beta = (1 - p_obs) * d_obs * c_obs
            return beta / (alpha + beta)  # = 1 / (1 + alpha / beta)

        g1, g0 = given(cfg.p_detect), given(cfg.p_false)

        def place(saw: bool) -> np.ndarray:  # p(e_q = 1 | the place's observation)
            l1 = cfg.p_detect if saw else 1 - cfg.p_detect
            l0 = cfg.p_false if saw else 1 - cfg.p_false
            return l1 * m / (l1 * m + l0 * (1 - m))

        t = [np.log((1 - e) * g0 + e * g1) for e in (place(False), place(True), m)]
        return t[0], t[1], t[2]

    def log_likelihoods(self, z: np.ndarray, n_places: int) -> tuple[np.ndarray, float]:
        """log p(Z | L) of the first ``n_places`` places (inverted evaluation) and of a new place."""
        t0, t1, t_avg = self.terms(z)
        base, diff = float(t0.sum()), t1 - t0
        end = self._offsets[n_places]
        ll = base + np.bincount(self._place_of[:end], weights=diff[self._words[:end]], minlength=n_places)
        if self.config.new_place == "mean-field":
            new = float(t_avg.sum())
        else:  # the training frames as sampled places
            samples = base + np.bincount(self._train_of, weights=diff[self._train_words],
                                         minlength=len(self.training))
            new = float(_logsumexp(samples) - np.log(len(samples)))
        return ll, new

    def posterior(self, observed: np.ndarray, n_places: int) -> tuple[np.ndarray, float]:
        """FAB-MAP's posterior over the first ``n_places`` places and the new place for an
        observation (word indices): (p(L_i | Z) per place, p(new | Z))."""
        cfg = self.config
        z = np.zeros(self.words.n, bool)
        z[observed] = True
        if n_places == 0:
            self._belief, self._belief_new = None, 1.0
            return np.zeros(0), 1.0
        ll, ll_new = self.log_likelihoods(z, n_places)
        ll, ll_new = ll / cfg.temperature, ll_new / cfg.temperature
        prior = self._prior(n_places)
        logs = np.concatenate([ll + np.log(np.maximum(prior * (1 - cfg.p_new), 1e-300)),
                               [ll_new + np.log(cfg.p_new)]])
        post = np.exp(logs - _logsumexp(logs))
        places, p_new = post[:-1], float(post[-1])
        total = places.sum()
        self._belief = places / total if total > 0 else None
        self._belief_new = p_new
        return places, p_new

    def _prior(self, n: int) -> np.ndarray:
        """Prior over ``n`` places: the last belief moved one place on (spread 1/4, 1/2, 1/4), in
        the share ``motion`` times the last frame's belief of a known place, the rest uniform."""
        uniform = np.full(n, 1.0 / n)
        b = self._belief
        if b is None or not len(b):
            return uniform
        moved = np.zeros(n + 2)
        for shift, w in ((0, 0.25), (1, 0.5), (2, 0.25)):
            moved[shift: shift + len(b)] += w * b[: n + 2 - shift]
        moved = moved[:n]
        if moved.sum() <= 0:
            return uniform
        share = self.config.motion * (1 - self._belief_new)
        return share * moved / moved.sum() + (1 - share) * uniform

    def add(self, observed: np.ndarray) -> None:
        """Add a frame's observation as the next place."""
        start, end = self._offsets[-1], self._offsets[-1] + len(observed)
        if end > len(self._words):
            size = max(end, 2 * len(self._words))
            self._words = np.resize(self._words, size)
            self._place_of = np.resize(self._place_of, size)
        self._words[start:end] = observed
        self._place_of[start:end] = len(self)
        self._offsets.append(end)


def _logsumexp(x: np.ndarray) -> float:
    top = float(np.max(x))
    return top + float(np.log(np.exp(x - top).sum()))
