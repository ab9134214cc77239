"""One query, stage by stage, over any index (a plain database, a sharded one, shards on a cluster):

1. **shortlist** — bag-of-words scores (:meth:`Searchable.query_words`); with ``whole`` the
   whole-image similarity of every image (:mod:`vocabtree.features.whole`) instead ("only") or
   added to them ("fuse"; docs/conditions.md);
2. **embedding** — the best ``embed_top`` scored again by Hamming embedding similarity (Jégou et al.
   2008; :mod:`vocabtree.vocab.embedding`), fused with their scores (:class:`~.embedding.Fusion`);
3. **verification** — RANSAC on the best ``verify_top`` (:mod:`vocabtree.verify`), and with
   ``affine_views`` the unverified ones again against each affine view of the query;
4. **contrast** — verified only when clearly ahead of the other tried candidates;
5. **re-rank** — verified first by inliers, then the other tried ones by score and consensus;
6. **expansion** — average query expansion (Chum et al. 2007) from the best verified results; the
   candidates it lifts into the best ``verify_top`` are verified too, and all re-ranked.

Each stage is a function of what the previous ones returned; the index answers only the
:class:`Searchable` calls, so a change to re-ranking never touches a database class.

A query enters where its caller stands: from an image (a path or bytes: its features are
extracted), from :class:`~vocabtree.features.Features` (quantised here), or as a :class:`Query`
whose word ids and signatures are known already (an image of the index querying it, as ``pairs``
does from what the index stores). :class:`Trace` keeps what each stage scored, for callers that
build on a query (the sequence matcher).
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from ..config import IndexConfig, QueryConfig, VerifyConfig
from ..errors import ParameterError
from ..features import Features
from ..features.views import View, extract_views
from ..features.whole import DENSE_UPSCALE, DENSE_WIDTH, WholeImage, fused
from ..index import top_k
from ..verify import Verification, contrast, contrast_floor, rerank
from ..verify.views import better, through_view
from ..vocab import Vocabulary
from ..vocab.embedding import Fusion, Signatures
from .hits import Hit


class Searchable(Protocol):
    """What the pipeline asks of an index (ids are the index's own)."""

    @property
    def vocabulary(self) -> Vocabulary: ...

    @property
    def config(self) -> IndexConfig: ...

    def query_words(self, words: np.ndarray, config: QueryConfig | None = None, **changes) -> list[Hit]:
        """The best images for a query given as word ids, by bag-of-words score."""
        ...

    def scores(self, words: np.ndarray, *, score: str | None = None, stop_words: int = 0,
               max_id: int | None = None, unmatched: float | None = None) -> np.ndarray:
        """Every image's bag-of-words score for a query given as word ids (by image id)."""
        ...

    def verify(self, features: Features, words: np.ndarray, ids: Sequence[int],
               config: VerifyConfig | None = None) -> dict[int, Verification]:
        """Geometric verification of a query against images by id."""
        ...

    def words(self, ids: Sequence[int]) -> list[np.ndarray]:
        """The word ids of each image's features, in ``ids`` order."""
        ...

    def signatures(self, ids: Sequence[int]) -> list[Signatures]:
        """The Hamming embedding signatures of each image's features, in ``ids`` order."""
        ...

    def embedding_scores(self, query: Signatures, ids: Sequence[int]) -> dict[int, float]:
        """Hamming embedding similarity of a query's signatures to images by id."""
        ...

    def paths(self, ids: Sequence[int]) -> dict[int, str]:
        """The path of each image by id."""
        ...

    @property
    def whole(self) -> WholeImage | None:
        """How the index describes whole images (None: it does not)."""
        ...

    def whole_cosines(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every image's whole-image cosines per block to a query's descriptor: (ids, (blocks, n))."""
        ...


@dataclass(frozen=True)
class _Plan:
    """What a query's settings ask of the stages."""

    config: QueryConfig
    embedded: bool  # the embedding stage runs
    shortlist: int  # candidates the embedding and verification look at
    bags: QueryConfig  # the shortlist's settings (min_score applies after the embedding)

    @property
    def wanted(self) -> int:
        return max(self.config.top, self.shortlist)


def plan(index: Searchable, config: QueryConfig) -> _Plan:
    """The stages ``config`` runs on ``index``."""
    embedded = bool(config.embed_top) and index.vocabulary.embedding is not None and config.whole != "only"
    shortlist = max(config.embed_top if embedded else 0, config.verify_top if config.verify else 0)
    return _Plan(config, embedded, shortlist, replace(config, min_score=None) if embedded else config)


@dataclass(frozen=True)
class Query:
    """A query whose features are at hand with what was computed of them: ``words`` (their word
    ids, quantised with the index's beam) and ``signatures`` (their Hamming embedding), each
    computed here when None; a compact store's features may carry its match codes as
    descriptors when both are given. ``exclude``: image ids left out of the results (the image
    itself, when an image of the index queries it); they take part in every stage before, as the
    image does in a query from its file, so the other results rank as that query's."""

    features: Features
    words: np.ndarray | None = None
    signatures: Signatures | None = None
    exclude: frozenset[int] = frozenset()


@dataclass
class Trace:
    """What a query computed on its way, stage by stage, for a caller that builds on it (a
    sequence matcher): the query's word ids; the bag-of-words score of each shortlisted image
    id (``bow``) and, asked for with ``every_score``, of every image (``scores``, by id: the
    row the shortlist was cut from); the score of each shortlisted image after the embedding
    stage (``shortlist``; the bag-of-words score when there is none) and the :class:`Fusion` it
    scored them by (None without the embedding; the images it did not shortlist score
    ``fusion(0, s)``); every candidate's verification (``verified``, after the contrast rule);
    and with ``QueryConfig.whole`` every image's whole-image similarity."""

    every_score: bool = False
    words: np.ndarray | None = None
    bow: dict[int, float] | None = None
    scores: np.ndarray | None = None
    shortlist: dict[int, float] | None = None
    fusion: Fusion | None = None
    verified: dict[int, Verification] | None = None
    #: with ``QueryConfig.whole``: every image's id and whole-image similarity (z units)
    whole: tuple[np.ndarray, np.ndarray] | None = None


def search(index: Searchable, image: str | os.PathLike | bytes | Features | Query, config: QueryConfig,
           timings: dict[str, float] | None = None, trace: Trace | None = None) -> list[Hit]:
    """The ``config.top`` best images of ``index`` for ``image`` (a path, bytes, features or a
    :class:`Query`), through every stage ``config`` asks for; ``timings`` (when given) receives
    each stage's milliseconds (extract, quantize, score, embed, verify, expand), ``trace`` what
    the query computed (:class:`Trace`)."""
    clock = Stages(timings)
    if isinstance(image, Query) and image.exclude:
        widened = replace(config, top=config.top + len(image.exclude))
        hits = search(index, replace(image, exclude=frozenset()), widened, timings, trace)
        return [h for h in hits if h.id not in image.exclude][: config.top]
    if isinstance(image, Query):
        q = image
        query_features(index.vocabulary, q.features, config)  # refuses what it refuses of features
    else:
        q = Query(query_features(index.vocabulary, image, config, index.whole))
    feats = q.features
    if not isinstance(image, Features | Query):
        clock.done("extract")
    words = q.words if q.words is not None else \
        index.vocabulary.quantize(feats.descriptors, index.config.beam)
    clock.done("quantize")
    p = plan(index, config)
    similar = whole_similarities(index, feats, config)
    hits = [] if config.whole == "only" else shortlist(index, words, p, trace)
    if similar is not None:
        hits = whole_stage(index, hits, similar, p)
    clock.done("score")
    embedder = index.vocabulary.embedding
    sig = None if not p.embedded or embedder is None else (
        q.signatures if q.signatures is not None else embedder.signatures(feats.descriptors, words))
    hits, ranks, fusion = embedding(index, sig, hits, p)
    if p.embedded:
        clock.done("embed")
    if trace is not None:
        trace.words, trace.shortlist, trace.fusion, trace.whole = words, ranks, fusion, similar
    if not config.verify or (config.whole == "only" and too_small(feats.width)):
        return hits[: config.top]
    raw, settled = until_settled(index, feats, words, [h.id for h in hits[: config.verify_top]], config)
    floor = contrast_floor(raw, config.verify_config)
    results = contrast(raw, floor)
    clock.done("verify")
    by_id = {h.id: h for h in hits}
    order = rerank([h.id for h in hits], results, ranks)
    verified = [i for i in order if results.get(i) is not None and results[i].verified]
    if config.expand and verified and config.whole != "only" and \
            not (settled and explained(results, config.verify_config)):  # expansion is the bag of words'
        more, ranks, results = expansion(index, feats, words, sig, verified, results, floor, p)
        order = rerank([h.id for h in more], results, ranks)
        # the verified keep the score the query gave them (those only the expansion found: its)
        kept = {i for i, v in results.items() if v.verified and i in by_id}
        by_id |= {h.id: h for h in more if h.id not in kept}
        clock.done("expand")
    if trace is not None:
        trace.verified = results
    return [Hit(i, by_id[i].path, by_id[i].score, results.get(i)) for i in order[: config.top]]


def shortlist(index: Searchable, words: np.ndarray, p: _Plan, trace: Trace | None = None) -> list[Hit]:
    """Stage 1: the best ``p.wanted`` images by bag-of-words score; the trace gets their scores,
    and every image's when it asks (``Trace.every_score``: the scores are then computed here,
    whole, and ranked as :meth:`Searchable.query_words` ranks them)."""
    if trace is not None and trace.every_score:
        cfg = p.bags
        scores = index.scores(words, score=cfg.score, stop_words=cfg.stop_words, max_id=cfg.max_id,
                              unmatched=-np.inf)
        trace.scores = scores
        hits = ranked(index, scores, p.wanted, cfg.min_score)
    else:
        hits = index.query_words(words, p.bags, top=p.wanted)
    if trace is not None:
        trace.bow = {h.id: h.score for h in hits}
    return hits


def ranked(index: Searchable, scores: np.ndarray, top: int, min_score: float | None = None) -> list[Hit]:
    """The ``top`` best images of a score row (ties by id), at least ``min_score``; an image that
    shares no term with the query scores ``-inf`` and is no match, nor is one whose catalogue row
    a writer removed since the index was read."""
    best = top_k(scores, top)
    if min_score is not None:
        best = best[scores[best] >= min_score]
    paths = index.paths(best.tolist())
    return [Hit(int(i), paths[int(i)], float(scores[i])) for i in best if int(i) in paths]




def query_features(vocabulary: Vocabulary, image: str | os.PathLike | bytes | Features,
                   config: QueryConfig, whole: WholeImage | None = None) -> Features:
    """The query's features, with its affine views when verification asks for them and its
    whole-image descriptor (by ``whole``, the index's) when ``config.whole`` asks for it."""
    views = config.affine_views if config.verify else 0
    if isinstance(image, Features):
        if views and not image.views:
            raise ParameterError("affine_views needs the query image, or its features from "
                                 "features.views.extract_views")
        return image
    return extract_views(image, vocabulary.feature, views, whole if config.whole != "off" else None)


def whole_similarities(index: Searchable, feats: Features, config: QueryConfig
                       ) -> tuple[np.ndarray, np.ndarray] | None:
    """Every image's id and whole-image similarity to the query (its blocks' cosines z-scored
    over the index and weighted by how far each block's best stands out,
    :func:`~vocabtree.features.whole.fused`), when ``config.whole`` asks for them; None otherwise."""
    if config.whole == "off":
        return None
    if index.whole is None:
        raise ParameterError(f"{getattr(index, 'path', 'the index')}: made without whole-image "
                             "descriptors; query it with whole='off' or make it with --whole")
    if feats.whole is None:
        raise ParameterError("whole-image queries need the query image, or features carrying "
                             "their descriptor (Features.whole)")
    ids, cosines = index.whole_cosines(feats.whole)
    return ids, fused(cosines)


def too_small(width: int) -> bool:
    """Whether a query ranked by its whole image alone is too small to be verified: its local
    features come from pixels interpolated more than ``DENSE_UPSCALE`` times (as its DenseVLAD
    block would). Nordland's 64×32 frames: verification lifted neighbouring places, recall@1
    0.448 -> 0.326."""
    return width * DENSE_UPSCALE < DENSE_WIDTH


def whole_stage(index: Searchable, hits: list[Hit], similar: tuple[np.ndarray, np.ndarray],
                p: _Plan) -> list[Hit]:
    """The shortlist with the whole-image similarity: alone ("only": the best ``wanted`` images
    by it), or added to the bag-of-words scores standardised against the shortlist ("fuse"; the
    best ``wanted`` by similarity join the shortlist, scoring as if no word matched)."""
    ids, sims = similar
    best = np.argsort(-sims, kind="stable")[: p.wanted]
    if p.config.whole == "only":
        paths = index.paths([int(i) for i in ids[best]])
        return [Hit(int(ids[k]), paths.get(int(ids[k]), ""), float(sims[k])) for k in best]
    by_id = {h.id: h for h in hits}
    extra = [int(ids[k]) for k in best if int(ids[k]) not in by_id]
    paths = index.paths(extra)
    pool = hits + [Hit(i, paths.get(i, ""), 0.0) for i in extra]
    bow = np.array([h.score for h in pool])
    spread = float(np.median(np.abs(bow - np.median(bow)))) or float(bow.std()) or 1.0
    sim_of = dict(zip(ids.tolist(), sims.tolist(), strict=True))
    score = (bow - np.median(bow)) / spread + np.array([sim_of.get(h.id, 0.0) for h in pool])
    out = [Hit(h.id, h.path, float(v)) for h, v in zip(pool, score, strict=True)]
    return sorted(out, key=lambda x: (-x.score, x.id))[: p.wanted]


def embedding(index: Searchable, sig: Signatures | None, hits: list[Hit],
              p: _Plan) -> tuple[list[Hit], dict[int, float], Fusion | None]:
    """``hits`` scored again, given the query's signatures ``sig``: the first ``shortlist`` by
    the :class:`Fusion` of their embedding similarity and score, the rest as if no signature
    matched (``fusion(0, s)``, below every shortlisted one), in score order, without those under
    ``min_score``; the score of each hit (what verification re-ranks by), and the fusion."""
    if sig is None or not hits:
        return hits, {h.id: h.score for h in hits}, None
    shortlist = hits[: p.shortlist]
    sims = index.embedding_scores(sig, [h.id for h in shortlist])
    h = np.array([sims[x.id] for x in shortlist])
    s = np.array([x.score for x in hits])
    fusion = Fusion.of(h, s[: len(shortlist)], p.config.embed_weight)
    fused = np.concatenate([fusion(h, s[: len(shortlist)]), fusion(0.0, s[len(shortlist):])])
    out = sorted((Hit(x.id, x.path, float(f)) for x, f in zip(hits, fused, strict=True)),
                 key=lambda x: (-x.score, x.id))
    if p.config.min_score is not None:
        out = [x for x in out if x.score >= p.config.min_score]
    return out, {x.id: x.score for x in out}, fusion


def verification(index: Searchable, feats: Features, words: np.ndarray, ids: list[int],
                 config: QueryConfig) -> dict[int, Verification]:
    """The candidates ``ids`` verified (with the affine views the query carries, when asked),
    before the contrast rule."""
    cfg = config.verify_config
    results = index.verify(feats, words, ids, cfg)
    if feats.views and config.affine_views:
        results = through_views(index, feats.views[: config.affine_views], results, cfg)
    return results


def until_settled(index: Searchable, feats: Features, words: np.ndarray, ids: list[int],
                  config: QueryConfig) -> tuple[dict[int, Verification], bool]:
    """The candidates ``ids`` (best first) verified as :func:`verification` does, in rounds down
    the list until the answer is settled: the last ``config.patience`` tried show no spatial
    evidence (:func:`unrelated`); the images after them rank by score, untried. The first round
    is twice ``patience`` (a photo's few true mates and the unrelated ones after them:
    ukb56+d's 8 of 20), each next one ``patience``; a round's candidates are verified together,
    on the index's threads. Returns the results and whether they settled (``patience`` 0: all
    verified, never settled)."""
    n = config.patience
    if not n:
        return verification(index, feats, words, ids, config), False
    cfg, start, size = config.verify_config, 0, 2 * n
    out: dict[int, Verification] = {}
    while start < len(ids):
        out |= verification(index, feats, words, ids[start: start + size], config)
        start, size = start + size, n
        tail = ids[:start][-n:]
        if len(tail) == n and all(unrelated(out[i], cfg) for i in tail):
            return out, True
    return out, False


def unrelated(v: Verification, cfg: VerifyConfig) -> bool:
    """A tried candidate without spatial evidence: fewer than ``min_inliers`` of its matches
    agree (an unrelated image reaches a few: 2–5 on ukb56+d)."""
    return not v.verified and v.evidence < cfg.min_inliers


def explained(results: dict[int, Verification], cfg: VerifyConfig) -> bool:
    """Whether every tried candidate is either verified or unrelated (:func:`unrelated`): none
    has the evidence of a true mate that failed its model, which query expansion may bring in."""
    return all(v.verified or unrelated(v, cfg) for v in results.values())


def through_views(index: Searchable, views: Sequence[View], results: dict[int, Verification],
                  cfg: VerifyConfig) -> dict[int, Verification]:
    """The candidates the query itself did not verify, verified against each affine view in turn
    until verified; each keeps its best outcome (:func:`~vocabtree.verify.views.better`). Without
    guided matching: a view's keypoints, squeezed along one axis, guide it to looser matches that
    moved graf img5's corners (1.59 -> 1.84 px; docs/verification.md)."""
    out = dict(results)
    cfg = replace(cfg, guided_radius=0.0)
    for k, view in enumerate(views, 1):
        todo = [i for i, v in out.items() if not v.verified]
        if not todo:
            break
        words = index.vocabulary.quantize(view.features.descriptors, index.config.beam)
        for i, v in index.verify(view.features, words, todo, cfg).items():
            v = through_view(v, view, k)
            if better(v, out[i]):
                out[i] = v
    return out


def expansion(index: Searchable, feats: Features, words: np.ndarray, sig: Signatures | None,
              verified: list[int], results: dict[int, Verification], floor: float | None,
              p: _Plan) -> tuple[list[Hit], dict[int, float], dict[int, Verification]]:
    """Average query expansion: the query's words (and signatures) and those of its best verified
    results score the index again; returns the new hits, their scores (as :func:`embedding`) and
    ``results`` with the candidates the expanded scores lift into the best ``verify_top``
    verified too, under the contrast ``floor`` the first candidates set. Untried, such a
    candidate ranked below every tried one, however little those matched (landmarks+d's
    Sacré-Cœur photos: mAP verified 0.9874 -> 0.9934)."""
    best = verified[: p.config.expand]
    more = index.query_words(np.concatenate([words, *index.words(best)]), p.bags,
                             top=p.wanted + len(verified))
    if sig is not None and index.vocabulary.embedding is not None:
        sig = index.vocabulary.embedding.joined([sig, *index.signatures(best)])
    more, ranks, _ = embedding(index, sig, more, p)
    lifted = [h.id for h in more[: p.config.verify_top] if h.id not in results]
    if lifted:
        results = results | contrast(verification(index, feats, words, lifted, p.config), floor)
    return more, ranks, results


class Stages:
    """Milliseconds per stage into ``out`` (when there is one)."""

    def __init__(self, out: dict[str, float] | None) -> None:
        self.out, self.t = out, time.perf_counter()

    def done(self, stage: str) -> None:
        if self.out is not None:
            t = time.perf_counter()
            self.out[stage] = round((t - self.t) * 1000, 2)
            self.t = t
