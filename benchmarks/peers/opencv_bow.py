"""OpenCV's bag of words as a peer: ``cv2.BOWKMeansTrainer`` + ``cv2.BOWImgDescriptorExtractor``
(flat vocabulary, exact nearest-word assignment with a FLANN matcher), ranked by tf-idf cosine.

Features are OpenCV SIFT with its defaults (1000 strongest), on images resized like vocabtree's
(longer side into [640, 1024]), so both systems see the same pixels.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from vocabtree.features import decode, read_bytes

NAME = "opencv-bow"


def _gray(path: str) -> np.ndarray:
    g = decode(read_bytes(path), path)
    h, w = g.shape
    s = 1024 / max(h, w) if max(h, w) > 1024 else (640 / max(h, w) if max(h, w) < 640 else 1.0)
    if s != 1.0:
        g = cv2.resize(g, (round(w * s), round(h * s)),
                       interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    return g


def rank(database: list[str], queries: list[str], words: int = 10000, seed: int = 0) -> dict:
    """Rankings (database indices, best first) for every query, with timings."""
    cv2.setRNGSeed(seed)
    sift = cv2.SIFT_create(nfeatures=1000)
    t = time.perf_counter()
    feats = {}
    for p in dict.fromkeys(database + queries):
        g = _gray(p)
        kps = sift.detect(g, None)
        kps, desc = sift.compute(g, kps)
        feats[p] = (g, kps, desc)
    feat_ms = (time.perf_counter() - t) / len(feats) * 1e3
    t = time.perf_counter()
    trainer = cv2.BOWKMeansTrainer(
        words, (cv2.TERM_CRITERIA_MAX_ITER + cv2.TERM_CRITERIA_EPS, 10, 1e-3), 1, cv2.KMEANS_PP_CENTERS
    )
    for p in database:
        if feats[p][2] is not None:
            trainer.add(feats[p][2])
    vocab = trainer.cluster()
    train_s = time.perf_counter() - t
    bow = cv2.BOWImgDescriptorExtractor(sift, cv2.FlannBasedMatcher())
    bow.setVocabulary(vocab)

    def hist(p):
        g, kps, _ = feats[p]
        h = bow.compute(g, kps) if kps else None
        return np.zeros(len(vocab), np.float32) if h is None else h[0]

    t = time.perf_counter()
    tf = np.array([hist(p) for p in database])
    add_ms = (time.perf_counter() - t) / len(database) * 1e3
    df = (tf > 0).sum(axis=0)
    idf = np.log(len(database) / np.maximum(df, 1))
    dvec = tf * idf
    dvec /= np.linalg.norm(dvec, axis=1, keepdims=True) + 1e-12
    rankings, top1, qtimes = [], [], []
    for q in queries:
        t = time.perf_counter()
        v = hist(q) * idf
        v /= np.linalg.norm(v) + 1e-12
        s = dvec @ v
        order = np.lexsort((np.arange(len(s)), -s))
        qtimes.append(time.perf_counter() - t)
        rankings.append(order.tolist())
        top1.append(float(s[order[0]]))
    return {"rankings": rankings, "top1": top1, "train_s": train_s, "add_ms": add_ms,
            "query_ms": float(np.median(qtimes)) * 1e3, "feat_ms": feat_ms,
            "settings": {"feature": "sift", "words": int(len(vocab)), "scoring": "tf-idf cosine"}}
