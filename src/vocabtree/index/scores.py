"""The six similarity scores, one object each (DBoW2's ScoringObject): how vectors are
normalised, which voting rule the kernel applies, and how voted sums become similarities.

Scores are similarities: higher is better, and the same image scores 1 under every one of them
(what the fused score of docs/cli.md divides by). On normalised vectors q (query) and d (image):

====================  =========================================  =======================
score                 definition                                 computed by voting as
====================  =========================================  =======================
``l1`` (default)      ``1 - |q - d|_1 / 2``  (Nistér & Stewénius) ``sum min(q_w, d_w)``
``l2``                ``1 - |q - d|_2 / sqrt(2)``                ``1 - sqrt(1 - q.d)``
``chi2``              ``1 - sum (q_w - d_w)^2 / (q_w + d_w) / 2`` ``2 sum q_w d_w / (q_w + d_w)``
``kl``                ``1 - sum q_w log(q_w / d_w)``             ``1 - base - sum q_w (log eps - log d_w)``
``bhattacharyya``     ``sum sqrt(q_w d_w)``                      the same sum
``dot``               ``sum q_w d_w / sum q_w^2``                the same sum, over the query's own
====================  =========================================  =======================

The sums on the right run over the words the query and the image share, so only the postings of
the query's words are read. l2 normalises by the L2 norm, dot by the number of features (with a
counting weighting), the others by the L1 norm; KL takes a missing d_w as eps. KL's divergence is
taken from 1 and the dot product divided by the query's with itself, so that the same image
scores 1: per-query constants, so the ranking is DBoW's (whose ``score`` of two BoW vectors,
:meth:`Vocabulary.score`, keeps DBoW's own values).
"""

from __future__ import annotations

import numpy as np

from .. import kernels

KL_EPS = float(np.finfo(np.float32).eps)


class Score:
    """A similarity score: ``norm`` ("l1", "l2" or "count"), the vote ``kernel`` rule, ``finish``."""

    name = ""
    kernel = kernels.L1
    norm = "l1"

    def finish(self, raw: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Voted sums ``raw`` to similarities (``q``: the query's normalised weights)."""
        return raw

    def image_scale(self, norm1: np.ndarray, norm2: np.ndarray, n_features: np.ndarray,
                    counting: bool) -> np.ndarray:
        """Per-image factor that normalises ``f(n_w) * g_w`` into the score's unit (float32)."""
        with np.errstate(divide="ignore"):
            if self.norm == "l2":
                s = 1.0 / np.sqrt(norm2)
            elif self.norm == "count":
                s = 1.0 / n_features if counting else np.ones(len(n_features))
            else:
                s = 1.0 / norm1
        return np.where(np.isfinite(s), s, 0.0).astype(np.float32)

    def query_weights(self, counts: np.ndarray, g: np.ndarray, counting: bool) -> np.ndarray:
        """Normalised query weights for terms with occurrence ``counts`` and word factors ``g``."""
        v = (counts.astype(np.float64) if counting else np.ones(len(counts))) * g
        if self.norm == "l2":
            v /= np.sqrt((v * v).sum()) or 1.0
        elif self.norm == "count":
            if counting:
                v /= counts.sum() or 1
        else:
            v /= v.sum() or 1.0
        return v.astype(np.float32)


class L1(Score):
    name = "l1"


#: Squared L2 distances below this are zero: the voted dot product of two unit vectors is only
#: good to a few float32 units in the last place, and ``sqrt`` turns one unit (1.2e-7) into a
#: score error of 3.5e-4 — the same image, voted in another order, scored 0.99965 or 1.0.
L2_RESOLUTION = 2.0**-20


class L2(Score):
    name, kernel, norm = "l2", kernels.L2, "l2"

    def finish(self, raw, q):
        d2 = 1.0 - raw
        return 1.0 - np.sqrt(np.where(d2 < L2_RESOLUTION, 0.0, d2))


class Chi2(Score):
    name, kernel = "chi2", kernels.CHI2

    def finish(self, raw, q):
        return 2.0 * raw


class KL(Score):
    name, kernel = "kl", kernels.KL

    def finish(self, raw, q):
        q = q[q > 0].astype(np.float64)
        base = float((q * (np.log(q) - np.log(KL_EPS))).sum())
        return 1.0 - (base + raw)


class Bhattacharyya(Score):
    name, kernel = "bhattacharyya", kernels.BHATTACHARYYA


class Dot(Score):
    name, kernel, norm = "dot", kernels.DOT, "count"

    def finish(self, raw, q):
        own = float(np.square(q.astype(np.float64)).sum())
        return raw / own if own > 0 else raw


#: The registry: score name -> its scoring object (names as in :data:`vocabtree.config.SCORES`).
SCORES: dict[str, Score] = {s.name: s for s in (L1(), L2(), Chi2(), KL(), Bhattacharyya(), Dot())}
