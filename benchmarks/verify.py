"""Geometric verification benchmark: cost per query, and false verifications.

    python benchmarks/verify.py [--data ../shared/data] [--seed 0] [--affine-views N] [--json]

- **cost**: database = the 56 UKBench images + the distractors (1,000 SIFT features an image);
  every UKBench image queries, features extracted beforehand. Reported: median ms of ``query``
  by the bag-of-words alone, with the Hamming embedding's re-scoring (the default) but without
  verification, with verification (top 20, no expansion) and with it and the default expansion,
  and the median per-query differences: the embedding's, the verification's own cost, and the
  expansion's.
- **false verifications** through the real CLI: database = the 56 UKBench images + the landmarks;
  each distractor queries with ``query --json`` (verified, the default); every verified result
  is a false one.

``--affine-views N`` measures both with the query's affine views (``query --affine-views``):
the cost then includes verifying the views, the extraction of the views is reported apart.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from vocabtree import Database, Vocabulary, extract_many, runtime
from vocabtree.config import QueryConfig, default
from vocabtree.features import list_images
from vocabtree.features.views import extract_views
from vocabtree.versions import versions

DEFAULT_VERIFY_TOP = default(QueryConfig, "verify_top")


def vocabtree(*args: str) -> str:
    out = subprocess.run([sys.executable, "-m", "vocabtree.cli", "--no-progress", *args],
                         capture_output=True, text=True, check=True)
    return out.stdout


def cost(ukb: list[str], dis: list[str], seed: int, tmp: str, views: int = 0) -> dict:
    images = ukb + dis
    Vocabulary.train(images, seed=seed, show_progress=False).save(f"{tmp}/v.vtv")
    with Database.create(f"{tmp}/db", f"{tmp}/v.vtv") as db:
        db.add(images, show_progress=False)
        feats = {s: r.features for s, r in extract_many(ukb, db.vocabulary.feature)}
        views_s = []
        if views:
            for q in ukb:
                t = time.perf_counter()
                feats[q] = extract_views(q, db.vocabulary.feature, views)
                views_s.append(time.perf_counter() - t)
        db.query(feats[ukb[0]], verify=True, affine_views=views)  # compile the kernels first
        bags, plain, verified, expanded, diff, more = [], [], [], [], [], []
        for q in ukb:
            t = time.perf_counter()
            db.query(feats[q], top=DEFAULT_VERIFY_TOP, verify=False, embed_top=0)
            bags.append(time.perf_counter() - t)
            t = time.perf_counter()
            db.query(feats[q], top=DEFAULT_VERIFY_TOP, verify=False)
            a = time.perf_counter() - t
            t = time.perf_counter()
            db.query(feats[q], top=DEFAULT_VERIFY_TOP, verify=True, expand=0, affine_views=views)
            b = time.perf_counter() - t
            t = time.perf_counter()
            db.query(feats[q], top=DEFAULT_VERIFY_TOP, verify=True, affine_views=views)
            c = time.perf_counter() - t
            plain.append(a)
            verified.append(b)
            expanded.append(c)
            diff.append(b - a)
            more.append(c - b)
    n_feat = statistics.median(len(f) for f in feats.values())
    return {"queries": len(ukb), "features_per_image_median": n_feat,
            "verify_top": DEFAULT_VERIFY_TOP, "affine_views": views,
            **({"extract_views_ms_median": round(statistics.median(views_s) * 1e3, 2)} if views else {}),
            "query_bags_ms_median": round(statistics.median(bags) * 1e3, 2),
            "query_ms_median": round(statistics.median(plain) * 1e3, 2),
            "embed_ms_median": round(statistics.median(a - b for a, b in zip(plain, bags, strict=True)) * 1e3,
                                     2),
            "query_verify_ms_median": round(statistics.median(verified) * 1e3, 2),
            "query_verify_expand_ms_median": round(statistics.median(expanded) * 1e3, 2),
            "verify_ms_median": round(statistics.median(diff) * 1e3, 2),
            "expand_ms_median": round(statistics.median(more) * 1e3, 2)}


def false_verifications(known: list[str], dis: list[str], seed: int, tmp: str, views: int = 0) -> dict:
    vocabtree("train", *known, "-o", f"{tmp}/u.vtv", "--seed", str(seed))
    vocabtree("add", f"{tmp}/udb", *known, "--vocab", f"{tmp}/u.vtv")
    lines = vocabtree("query", f"{tmp}/udb", *dis, "--json",
                      "--top", str(DEFAULT_VERIFY_TOP), "--affine-views", str(views)).splitlines()
    results = [json.loads(line) for line in lines]
    false = [(r["query"], h["path"], h["inliers"]) for r in results for h in r["results"]
             if h["verified"]]
    tried = [h["inliers"] for r in results for h in r["results"] if h["model"] is not None]
    return {"distractor_queries": len(results), "false_verified": len(false), "false": false,
            "max_inliers_unverified": max((h["inliers"] for r in results for h in r["results"]
                                           if not h["verified"]), default=0),
            "models_fitted": len(tried)}


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--affine-views", type=int, default=0, metavar="N")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    ukb = list_images([args.data / "ukbench56" / "images"])
    dis = list_images([args.data / "distractors"])
    landmarks = list_images([args.data / "landmarks" / "images"])
    with tempfile.TemporaryDirectory() as tmp:
        out = {"cost": cost(ukb, dis, args.seed, tmp, args.affine_views),
               "false_verification": false_verifications(ukb + landmarks, dis, args.seed, tmp,
                                                         args.affine_views)}
    out["versions"] = versions()  # what the figures were measured with
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
