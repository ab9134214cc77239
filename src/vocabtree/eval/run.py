"""Running a protocol the way a user runs the tool: a vocabulary is trained on the database images
(:meth:`Vocabulary.train`, the defaults of ``vocabtree train``), a database is built
(:meth:`Database.add`; with ``shards``, a :class:`ShardedDatabase`) and each query is answered by
:meth:`Database.query`. A ``cluster`` (:class:`vocabtree.distributed.DaskWork`) extracts the
training sample and the database images on its workers, and answers the queries from shards it
holds."""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from ..config import AddConfig, FeatureConfig, IndexConfig, QueryConfig, SequenceConfig, TreeConfig
from ..database import Database, Index
from ..errors import Error, ParameterError, describe
from ..features import Features
from ..features.views import extract_views
from ..loops import SequenceAnswer, SequenceMatcher
from ..sharding import ShardedDatabase
from ..versions import versions
from ..vocab import Vocabulary
from .datasets import Benchmark
from .metrics import corner_error, metrics, precision_recall


@dataclass(frozen=True)
class Settings:
    """The settings of a run: the same objects ``train``, ``add`` and ``query`` are built from.
    ``query.top`` is how many results each query lists in the output (metrics use full rankings)."""

    feature: FeatureConfig = field(default_factory=FeatureConfig)
    tree: TreeConfig = field(default_factory=TreeConfig)
    index: IndexConfig = field(default_factory=IndexConfig)
    query: QueryConfig = field(default_factory=QueryConfig)
    add: AddConfig = field(default_factory=AddConfig)
    #: two traversals (vpr): the queries also answered in order by a sequence matcher
    sequence: SequenceConfig | None = None

    def summary(self) -> dict:
        """The flat, JSON-ready form that results report."""
        return {"feature": self.feature.kind, "max_features": self.feature.max_features,
                "first_octave": self.feature.first_octave,
                "branching": self.tree.branching, "depth": self.tree.depth, "seed": self.tree.seed,
                "sample": self.tree.sample, "max_iter": self.tree.max_iter, "centres": self.tree.centres,
                "weighting": self.index.weighting, "batch_size": self.add.batch_size,
                "top": self.query.top, "score": self.index.score, "score_levels": self.index.score_levels,
                "beam": self.index.beam, "verify": self.query.verify, "verify_top": self.query.verify_top,
                "expand": self.query.expand, "embed_top": self.query.embed_top,
                "embed_weight": self.query.embed_weight, "whole": self.query.whole,
                "sequence": None if self.sequence is None else self.sequence.length}


class Cluster(Protocol):
    """Where a run's extraction and queries can go instead of this process."""

    def descriptors(self, images: list, feature: FeatureConfig) -> Iterable[np.ndarray]:
        """Descriptor arrays of ``images``, in order (bad images left out)."""

    def extract(self, vocabulary: Vocabulary, beam: int) -> Callable:
        """An ``extract`` for :meth:`Database.add`."""

    def open(self, path: Path) -> AbstractContextManager[Index]:
        """The database at ``path``, queried there."""


@dataclass
class _Answers:
    rankings: list = field(default_factory=list)
    top1: list = field(default_factory=list)
    query_s: list = field(default_factory=list)
    feature_s: list = field(default_factory=list)
    failed: list = field(default_factory=list)
    corners: dict = field(default_factory=dict)
    sequence: list = field(default_factory=list)


def run(protocol: Benchmark, settings: Settings | None = None, workdir: str | os.PathLike | None = None,
        show_progress: bool | None = None, vocabulary: Vocabulary | None = None,
        shards: int | None = None, cluster: Cluster | None = None) -> dict:
    """Train (unless ``vocabulary`` is given), index (in ``shards`` shards when given) and query
    ``protocol`` (on ``cluster`` when given); returns metrics, rankings and timings."""
    settings = settings or Settings()
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="vocabtree-eval-")
        workdir = tmp.name
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        data = protocol.database if cluster is None else cluster.descriptors(protocol.database,
                                                                              settings.feature)
        voc = vocabulary or Vocabulary.train(data, settings.tree, feature=settings.feature,
                                             show_progress=show_progress)
        train_s = time.perf_counter() - t0
        db_path = work / "database.vtdb"
        if db_path.exists():
            raise Error(describe(db_path, "already exists; give an empty --workdir"))
        voc.save(work / "vocabulary.vtv")
        t0 = time.perf_counter()
        vocab_file = work / "vocabulary.vtv"
        made: Index = Database.create(db_path, vocab_file, settings.index) if shards is None else \
            ShardedDatabase.create(db_path, vocab_file, shards, settings.index)
        with made as db:
            extract = None if cluster is None else cluster.extract(db.vocabulary, db.config.beam)
            report = db.add(protocol.database, settings.add, show_progress=show_progress, extract=extract)
            add_ms = (time.perf_counter() - t0) / max(len(protocol.database), 1) * 1e3
            with nullcontext(db) if cluster is None else cluster.open(db_path) as searcher:
                answers = _answer_sequence(db, protocol, settings, searcher) if settings.sequence \
                    else _answer(db, protocol, settings, searcher)
    finally:
        if tmp is not None:
            tmp.cleanup()
    out = {
        "protocol": protocol.name,
        "settings": {**settings.summary(), "depth": voc.depth, "words": voc.n_words},
        "database_images": len(protocol.database) - len(report.skipped),
        "queries": len(protocol.queries),
        **metrics(protocol, answers.rankings, answers.top1),
        "train_s": round(train_s, 3),
        "add_ms": round(add_ms, 2),
        "query_ms": round(float(np.median(answers.query_s)) * 1e3, 3) if answers.query_s else None,
        "feat_ms": round(float(np.median(answers.feature_s)) * 1e3, 2) if answers.feature_s else None,
        "skipped": [r for _, r in report.skipped] + answers.failed,
        "versions": versions(),
    }
    if answers.sequence and settings.sequence is not None:
        out["sequence"] = sequence_figures(protocol, answers.sequence, settings.sequence)
    if answers.corners:
        out["corner_error"] = dict(sorted(answers.corners.items()))
    out["per_query"] = [
        {"query": q, "ap": ap, "top": [protocol.database[i] for i in r[: settings.query.top]]}
        for q, ap, r in zip(protocol.queries, out.pop("ap"), answers.rankings, strict=True)
    ]
    return out


def _answer(db: Index, protocol: Benchmark, settings: Settings, searcher: Index) -> _Answers:
    """Every query's full ranking (database indices), top-1 score, timings and, for homography
    sequences with verification, the corner error of each verified homography; ``searcher``
    answers the queries (``db`` itself, or the same database elsewhere)."""
    slot = _ids_by_path(db)
    index_of = {slot[p]: i for i, p in enumerate(protocol.database) if p in slot}
    query = replace(settings.query, top=max(len(protocol.database), 1))
    a = _Answers()
    for qi, q in enumerate(protocol.queries):
        t = time.perf_counter()
        try:
            feats = extract_views(q, settings.feature, query.affine_views if query.verify else 0,
                                  searcher.whole if query.whole != "off" else None)
            a.feature_s.append(time.perf_counter() - t)
            box = protocol.boxes[qi] if protocol.boxes else None
            if box is not None:
                feats = _crop(feats, box)
        except Error as e:
            a.failed.append(str(e))
            a.rankings.append([])
            a.top1.append(-np.inf)
            continue
        t = time.perf_counter()
        hits = searcher.query(feats, query)
        a.query_s.append(time.perf_counter() - t)
        if settings.query.verify and protocol.homographies:
            for h in hits:
                i = index_of[h.id]
                if i in protocol.homographies:
                    v = h.verification
                    m = v.matrix if v is not None and v.verified and v.model == "homography" else None
                    a.corners[Path(protocol.database[i]).name] = None if m is None else corner_error(
                        m, protocol.homographies[i], feats.width, feats.height)
        a.rankings.append([index_of[h.id] for h in hits])
        a.top1.append(hits[0].score if hits else -np.inf)
    return a


def _answer_sequence(db: Index, protocol: Benchmark, settings: Settings, searcher: Index) -> _Answers:
    """Two traversals answered in query order by a :class:`SequenceMatcher` over the reference in
    database order: each query's single-image ranking (as :func:`_answer`) and its sequence answer."""
    if protocol.name != "vpr":
        raise ParameterError(f"sequence queries need two traversals (vpr), not {protocol.name}")
    slot = _ids_by_path(db)
    order = [slot[p] for p in protocol.database if p in slot]
    index_of = {i: k for k, i in enumerate(order)}
    query = replace(settings.query, top=max(len(protocol.database), 1))
    matcher = SequenceMatcher(searcher, settings.sequence, query, reference=order)
    a = _Answers()
    for q in protocol.queries:
        t = time.perf_counter()
        answer = matcher.process(q)
        a.query_s.append(time.perf_counter() - t)
        if answer.match is None:
            a.failed.append(answer.reason)
        hits = answer.hits
        a.rankings.append([index_of[h.id] for h in hits if h.id in index_of])
        a.top1.append(hits[0].score if hits else -np.inf)
        a.sequence.append(answer)
    return a


def sequence_figures(protocol: Benchmark, answers: list[SequenceAnswer], config: SequenceConfig) -> dict:
    """recall@1, the precision-recall curve of the sequence scores and recall at 100 % precision of
    sequence answers (database ids as the protocol's reference indices), with each frame's answer."""
    index = {p: i for i, p in enumerate(protocol.database)}
    correct = [a.path is not None and index.get(a.path) in rel for a, rel in zip(answers, protocol.relevant,
                                                                                   strict=True)]
    pr = precision_recall([-np.inf if a.score is None else a.score for a in answers], correct)
    return {"length": config.length, "recall@1": float(np.mean(correct)) if correct else 0.0,
            "pr_auc": pr["auc"], "recall@100%precision": pr["recall_at_100_precision"],
            "pr_curve": {"precision": pr["precision"], "recall": pr["recall"]},
            "per_frame": [{**a.to_json(q), "correct": c}
                          for a, q, c in zip(answers, protocol.queries, correct, strict=True)]}


def _ids_by_path(db: Index) -> dict[str, int]:
    """The first image id of each path in the database."""
    slot: dict[str, int] = {}
    for r in db.rows():
        slot.setdefault(r["path"], r["id"])
    return slot


def _crop(feats: Features, box: tuple[float, float, float, float]) -> Features:
    """Only the features inside an (x0, y0, x1, y1) query box."""
    x0, y0, x1, y1 = box
    keep = ((feats.xy[:, 0] >= x0) & (feats.xy[:, 0] <= x1) & (feats.xy[:, 1] >= y0)
            & (feats.xy[:, 1] <= y1))
    if not keep.any():
        raise Error(f"query box {box} holds no features")
    return feats.subset(keep)
