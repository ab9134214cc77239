"""Evaluation: dataset layouts (UKBench, Holidays, Oxford/Paris, two-traversal VPR, homography
sequences) and the standard metrics (N-S score, mAP, recall@N, precision-recall of top-1 scores).

Every protocol is run the way a user runs the tool: a vocabulary is trained on the database images
(:meth:`Vocabulary.train`, same defaults as ``vocabtree train``), a database is built
(:meth:`Database.add`) and each query is answered by :meth:`Database.query`.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .database import DEFAULT_BEAM, DEFAULT_SCORE_LEVELS, DEFAULT_VERIFY_TOP, Database
from .errors import Error, FormatError, describe
from .features import FeatureConfig, extract, list_images
from .vocabulary import DEFAULT_DEPTH, Vocabulary

# --------------------------------------------------------------------------- metrics


def average_precision(ranked: Sequence[int], relevant: set[int], junk: set[int] = frozenset()) -> float:
    """Average precision of a ranking, as Oxford's ``compute_ap``: junk is skipped, precision is
    integrated with the trapezoid rule over recall steps. No relevant items: 0."""
    if not relevant:
        return 0.0
    ap, hits, pos = 0.0, 0, 0
    old_recall, old_precision = 0.0, 1.0
    for item in ranked:
        if item in junk:
            continue
        pos += 1
        if item in relevant:
            hits += 1
            recall, precision = hits / len(relevant), hits / pos
            ap += (recall - old_recall) * (old_precision + precision) / 2
            old_recall, old_precision = recall, precision
        else:
            old_precision = hits / pos
    return ap


def ns_score(rankings: Sequence[Sequence[int]], relevant: Sequence[set[int]], k: int = 4) -> float:
    """Nistér-Stewénius score: mean number of relevant items in the top ``k``."""
    if not rankings:
        return 0.0
    return float(np.mean([len(set(r[:k]) & rel) for r, rel in zip(rankings, relevant, strict=True)]))


def recall_at(rankings: Sequence[Sequence[int]], relevant: Sequence[set[int]], k: int) -> float:
    """Fraction of queries with at least one relevant item in the top ``k``."""
    if not rankings:
        return 0.0
    return float(np.mean([bool(set(r[:k]) & rel) for r, rel in zip(rankings, relevant, strict=True)]))


def precision_recall(top1_scores: Sequence[float], top1_correct: Sequence[bool]) -> dict:
    """Precision and recall when only top-1 answers scoring at least a threshold are accepted.

    Returns the curve (thresholds from high to low), its area (trapezoid, starting at recall 0
    with the first precision) and the highest recall reached at precision 1.
    """
    s = np.asarray(top1_scores, dtype=np.float64)
    c = np.asarray(top1_correct, dtype=bool)
    if len(s) == 0:
        return {"precision": [], "recall": [], "auc": 0.0, "recall_at_100_precision": 0.0}
    order = np.lexsort((np.arange(len(s)), -s))
    tp = np.cumsum(c[order])
    accepted = np.arange(1, len(s) + 1)
    # only cut between distinct scores: tied answers are accepted together
    last = np.r_[s[order][1:] != s[order][:-1], True]
    precision = (tp / accepted)[last]
    recall = (tp / len(s))[last]
    p = np.r_[precision[0], precision]
    r = np.r_[0.0, recall]
    auc = float(np.sum((r[1:] - r[:-1]) * (p[1:] + p[:-1]) / 2))
    perfect = recall[precision >= 1.0]
    return {
        "precision": precision.tolist(), "recall": recall.tolist(), "auc": auc,
        "recall_at_100_precision": float(perfect.max()) if len(perfect) else 0.0,
    }


# --------------------------------------------------------------------------- layouts


@dataclass
class Protocol:
    """A dataset laid out for evaluation. ``relevant``/``junk`` index into ``database``."""

    name: str
    database: list[str]
    queries: list[str]
    relevant: list[set[int]]
    junk: list[set[int]] = field(default_factory=list)
    boxes: list[tuple[float, float, float, float] | None] = field(default_factory=list)
    #: homography layout: true homography from the query to a database image, by database index
    homographies: dict[int, np.ndarray] = field(default_factory=dict)


_UKB = re.compile(r"ukbench(\d+)\.\w+$", re.IGNORECASE)


def ukbench(root: str | os.PathLike, distractors: Sequence[str | os.PathLike] = ()) -> Protocol:
    """UKBench: ``ukbenchNNNNN.jpg``, group NNNNN // 4; every UKBench image queries (itself included)."""
    ukb = [p for p in list_images([root]) if _UKB.search(p)]
    if not ukb:
        raise FormatError(describe(root, "no ukbenchNNNNN images found"))
    extra = list_images(distractors)
    group = [int(_UKB.search(p).group(1)) // 4 for p in ukb]
    members: dict[int, set[int]] = {}
    for i, g in enumerate(group):
        members.setdefault(g, set()).add(i)
    return Protocol("ukbench", ukb + extra, ukb, [members[g] for g in group])


def holidays(root: str | os.PathLike) -> Protocol:
    """INRIA Holidays: ``NNNNNN.jpg``; block = NNNNNN // 100; the first image of a block queries,
    the others of its block are relevant; the query itself is junk (it is in the database)."""
    imgs = sorted((p for p in list_images([root]) if re.fullmatch(r"\d+", Path(p).stem)),
                  key=lambda p: int(Path(p).stem))
    if not imgs:
        raise FormatError(describe(root, "no Holidays images (NNNNNN.jpg) found"))
    ids = [int(Path(p).stem) for p in imgs]
    blocks: dict[int, list[int]] = {}
    for i, n in enumerate(ids):
        blocks.setdefault(n // 100, []).append(i)
    queries, relevant, junk = [], [], []
    for members in blocks.values():
        q = members[0]
        queries.append(imgs[q])
        relevant.append(set(members[1:]))
        junk.append({q})
    return Protocol("holidays", imgs, queries, relevant, junk)


def oxford(root: str | os.PathLike, gt_dir: str | os.PathLike) -> Protocol:
    """Oxford5k / Paris6k: ``NAME_query.txt`` holds ``image x0 y0 x1 y1`` (image name may carry an
    ``oxc1_`` prefix); relevant = ``_good`` + ``_ok``; ``_junk`` ignored. The query is its box."""
    imgs = list_images([root])
    index = {Path(p).stem: i for i, p in enumerate(imgs)}
    gt_dir = Path(gt_dir)
    qfiles = sorted(gt_dir.glob("*_query.txt"))
    if not qfiles:
        raise FormatError(describe(gt_dir, "no *_query.txt ground-truth files"))

    def names(path: Path) -> set[int]:
        if not path.exists():
            return set()
        return {index[n] for n in path.read_text().split() if n in index}

    queries, relevant, junk, boxes = [], [], [], []
    for qf in qfiles:
        base = qf.name[: -len("_query.txt")]
        fields = qf.read_text().split()
        name = re.sub(r"^oxc1_", "", fields[0])
        if name not in index:
            raise FormatError(describe(qf, f"query image {name!r} not under {root}"))
        queries.append(imgs[index[name]])
        boxes.append(tuple(float(v) for v in fields[1:5]))
        relevant.append(names(gt_dir / f"{base}_good.txt") | names(gt_dir / f"{base}_ok.txt"))
        junk.append(names(gt_dir / f"{base}_junk.txt"))
    return Protocol("oxford", imgs, queries, relevant, junk, boxes)


def vpr(ref: str | os.PathLike, query: str | os.PathLike, gt_file: str | os.PathLike) -> Protocol:
    """Two traversals: database ``ref``, queries ``query``; ``gt_file`` maps a query's integer file
    stem to the integer stems of its matching ref images (``{"k": [j, ...]}``)."""
    refs, qs = list_images([ref]), list_images([query])
    try:
        raw = json.loads(Path(gt_file).read_text())
        gt = {int(k): {int(j) for j in v} for k, v in (raw.items() if isinstance(raw, dict) else raw)}
    except (OSError, ValueError, TypeError) as e:
        raise FormatError(describe(gt_file, f"cannot read ground truth ({e})")) from None
    ref_index = {int(Path(p).stem): i for i, p in enumerate(refs)}
    keep = [q for q in qs if int(Path(q).stem) in gt]
    relevant = [{ref_index[j] for j in gt[int(Path(q).stem)] if j in ref_index} for q in keep]
    return Protocol("vpr", refs, keep, relevant)


def homography(seq: str | os.PathLike) -> Protocol:
    """Oxford-affine (``img1..imgN`` + ``H1toNp``) or HPatches (``1..N.ppm`` + ``H_1_N``) sequence:
    database = all images, query = the first; relevant = the others, ranked without the query."""
    seq = Path(seq)
    imgs = list_images([seq])
    first = [p for p in imgs if Path(p).stem in ("img1", "1")]
    if not first:
        raise FormatError(describe(seq, "no img1 / 1 image (Oxford-affine or HPatches layout)"))
    q = imgs.index(first[0])
    truth = {}
    for i, p in enumerate(imgs):
        stem = Path(p).stem
        name = f"H1to{stem[3:]}p" if stem.startswith("img") else f"H_1_{stem}"
        if i != q and (seq / name).is_file():
            try:
                truth[i] = np.loadtxt(seq / name).reshape(3, 3)
            except ValueError:
                raise FormatError(describe(seq / name, "not a 3x3 matrix of numbers")) from None
    return Protocol("homography", imgs, [imgs[q]], [set(range(len(imgs))) - {q}], junk=[{q}],
                    homographies=truth)


# --------------------------------------------------------------------------- running


@dataclass
class Settings:
    """The options shared with ``train``/``add``/``query``."""

    feature: str = "sift"
    max_features: int = 1000
    branching: int = 10
    depth: int = DEFAULT_DEPTH
    seed: int = 0
    top: int = 10
    score: str = "l1"
    score_levels: int = DEFAULT_SCORE_LEVELS
    beam: int = DEFAULT_BEAM
    verify: bool = False
    verify_top: int = DEFAULT_VERIFY_TOP


def corner_error(estimated: np.ndarray, truth: np.ndarray, width: int, height: int) -> float:
    """Mean distance (pixels) between the image corners mapped by two homographies."""
    c = np.array([[0, 0, 1], [width, 0, 1], [width, height, 1], [0, height, 1]], float)
    a, b = c @ np.asarray(estimated, float).T, c @ np.asarray(truth, float).T
    return float(np.linalg.norm(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:], axis=1).mean())


def run(protocol: Protocol, settings: Settings, workdir: str | os.PathLike | None = None,
        show_progress: bool | None = None) -> dict:
    """Train, index and query ``protocol``; returns metrics, rankings and timings."""
    cfg = FeatureConfig(kind=settings.feature, max_features=settings.max_features)
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="vocabtree-eval-")
        workdir = tmp.name
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        voc = Vocabulary.train(protocol.database, feature=cfg, branching=settings.branching,
                               depth=settings.depth, seed=settings.seed, show_progress=show_progress)
        train_s = time.perf_counter() - t0
        voc_path = work / "vocabulary.vtv"
        voc.save(voc_path)
        db_path = work / "database.vtdb"
        if db_path.exists():
            raise Error(describe(db_path, "already exists; give an empty --workdir"))
        t0 = time.perf_counter()
        with Database.create(db_path, voc_path, score=settings.score,
                             score_levels=settings.score_levels, beam=settings.beam) as db:
            report = db.add(protocol.database, show_progress=show_progress)
            add_ms = (time.perf_counter() - t0) / max(len(protocol.database), 1) * 1e3
            slot = {}
            for r in db.images():
                slot.setdefault(r["path"], r["id"])
            index_of = {slot[p]: i for i, p in enumerate(protocol.database) if p in slot}
            rankings, top1, qtimes, ftimes, failed = [], [], [], [], []
            corners: dict[str, float | None] = {}
            for qi, q in enumerate(protocol.queries):
                t = time.perf_counter()
                try:
                    feats = extract(q, cfg)
                    ftimes.append(time.perf_counter() - t)
                except Error as e:
                    failed.append(str(e))
                    rankings.append([])
                    top1.append(-np.inf)
                    continue
                box = protocol.boxes[qi] if protocol.boxes else None
                if box is not None:
                    feats = _crop(feats, box)
                t = time.perf_counter()
                hits = db.query(feats, top=len(protocol.database), verify=settings.verify,
                                verify_top=settings.verify_top)
                qtimes.append(time.perf_counter() - t)
                if settings.verify and protocol.homographies:
                    for h in hits:
                        i = index_of[h.id]
                        if i in protocol.homographies:
                            v = h.verification
                            ok = v is not None and v.verified and v.model == "homography"
                            corners[Path(protocol.database[i]).name] = corner_error(
                                v.matrix, protocol.homographies[i], feats.width, feats.height
                            ) if ok else None
                rankings.append([index_of[h.id] for h in hits])
                top1.append(hits[0].score if hits else -np.inf)
    finally:
        if tmp is not None:
            tmp.cleanup()
    out = {
        "protocol": protocol.name,
        "settings": {**settings.__dict__, "depth": voc.depth, "words": voc.n_words},
        "database_images": len(protocol.database) - len(report.skipped),
        "queries": len(protocol.queries),
        **metrics(protocol, rankings, top1),
        "train_s": round(train_s, 3),
        "add_ms": round(add_ms, 2),
        "query_ms": round(float(np.median(qtimes)) * 1e3, 3) if qtimes else None,
        "feat_ms": round(float(np.median(ftimes)) * 1e3, 2) if ftimes else None,
        "skipped": [r for _, r in report.skipped] + failed,
    }
    if corners:
        out["corner_error"] = dict(sorted(corners.items()))
    out["per_query"] = [
        {"query": q, "ap": ap, "top": [protocol.database[i] for i in r[: settings.top]]}
        for q, ap, r in zip(protocol.queries, out.pop("ap"), rankings, strict=True)
    ]
    return out


def metrics(protocol: Protocol, rankings: Sequence[Sequence[int]],
            top1: Sequence[float | None]) -> dict:
    """The protocol's figures from full rankings (database indices, best first) and the top-1
    scores (``None`` for systems that give none: then no precision-recall figures)."""
    junk = protocol.junk or [set() for _ in protocol.queries]
    aps = [average_precision(r, rel, j) for r, rel, j in zip(rankings, protocol.relevant, junk, strict=True)]
    clean = [[i for i in r if i not in j] for r, j in zip(rankings, junk, strict=True)]  # junk is no miss
    out = {
        "map": float(np.mean(aps)) if aps else 0.0,
        "recall@1": recall_at(clean, protocol.relevant, 1),
        "recall@5": recall_at(clean, protocol.relevant, 5),
        "recall@10": recall_at(clean, protocol.relevant, 10),
        "ap": aps,
    }
    if protocol.name == "ukbench":
        out["ns_score"] = ns_score(rankings, protocol.relevant, 4)
    if protocol.name == "vpr" and all(s is not None for s in top1):
        correct = [bool(r) and r[0] in rel for r, rel in zip(rankings, protocol.relevant, strict=True)]
        pr = precision_recall(top1, correct)
        out["pr_auc"] = pr["auc"]
        out["recall@100%precision"] = pr["recall_at_100_precision"]
        out["pr_curve"] = {"precision": pr["precision"], "recall": pr["recall"]}
    if protocol.name == "homography":
        ranking = clean[0]  # without the query itself, which is in the database
        out["ranks"] = {Path(protocol.database[i]).name: ranking.index(i) + 1 if i in ranking else None
                        for i in sorted(protocol.relevant[0])}
    return out


def _crop(feats, box):
    """Only the features inside an (x0, y0, x1, y1) query box."""
    x0, y0, x1, y1 = box
    keep = ((feats.xy[:, 0] >= x0) & (feats.xy[:, 0] <= x1) & (feats.xy[:, 1] >= y0)
            & (feats.xy[:, 1] <= y1))
    if not keep.any():
        raise Error(f"query box {box} holds no features")
    return type(feats)(feats.xy[keep], feats.size[keep], feats.angle[keep],
                       feats.descriptors[keep], feats.width, feats.height)


def plot(result: dict, out: str | os.PathLike) -> None:
    """Precision-recall curve (vpr) or per-query AP (other protocols) as a PNG."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise Error("--plot needs matplotlib: pip install 'vocabtree[plot]'") from None
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    if "pr_curve" in result:
        ax.plot(result["pr_curve"]["recall"], result["pr_curve"]["precision"], marker=".")
        ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02),
               title=f"{result['protocol']}: top-1 precision-recall (AUC {result['pr_auc']:.3f})")
    else:
        aps = [q["ap"] for q in result["per_query"]]
        ax.bar(range(len(aps)), aps, width=1.0)
        ax.set(xlabel="query", ylabel="average precision", ylim=(0, 1.02),
               title=f"{result['protocol']}: per-query AP (mAP {result['map']:.3f})")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
