"""The whole query's cost, file to results, against OpenCV's own SIFT in the same run.

    python benchmarks/e2e.py [--data ../shared/data] [--seed 0] [--clients 1 4] [--repeats 3]
                             [--first-octave -1|0] [--json FILE]

Two databases are built (ukb56+d and landmarks+d, default tree and settings), and each is queried
in this one process with the default ``vocabtree query`` settings (verified, expanded) by its
protocol's query images (the 56 UKBench images, the 23 landmarks). Per query and interleaved:

- ``reference``: ``cv2.SIFT_create()`` with OpenCV's defaults on the decoded gray image;
- ``decode`` and ``extract`` (vocabtree's extraction of the same decoded image; it and the
  reference ``--repeats`` times each, interleaved, each query's median), then the query's
  own stages (``quantize``, ``score``, ``embed``, ``verify``, ``expand``) given those features;
- ``whole``: ``Database.query(path)``, file to results.

Then each database is served (``vocabtree serve`` on 127.0.0.1, uvicorn) and its query images are
posted to ``/api/query`` (default settings) by 1 and by 4 concurrent clients: latency median and
p95, queries a second. Ingestion: ``Database.add`` of the database's images against the bare
extraction of the same images on the same threads (``extract_many``), timed before and after it,
and the keypoint files' bytes a feature (numba's kernels loaded by a first ``add`` of one image
into another database, as the queries are timed after four warm ones).
Medians and p95 in ms; ratios are of medians measured in this run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import httpx

from vocabtree import Database, Vocabulary, extract_many, runtime
from vocabtree.config import FeatureConfig, QueryConfig, TreeConfig
from vocabtree.features import decode, extract_gray, list_images
from vocabtree.versions import versions

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from serve import KEY, percentile, start_server  # noqa: E402

STAGES = ("decode", "extract", "quantize", "score", "embed", "verify", "expand")


def protocols(data: Path) -> dict[str, tuple[list[str], list[str]]]:
    """name -> (database images, query images)."""
    ukb = list_images([data / "ukbench56" / "images"])
    dis = list_images([data / "distractors"])
    land = list_images([data / "landmarks" / "images"])
    return {"ukb56+d": (ukb + dis, ukb), "landmarks+d": (land + ukb + dis, land)}


def summary(values: list[float]) -> dict:
    return {"median": round(statistics.median(values), 2), "p95": round(percentile(values, 95), 2)}


def ingest(db_path: Path, voc: Vocabulary, images: list[str]) -> dict:
    """``add`` of ``images`` against their bare extraction on the same threads."""
    def bare() -> float:
        t = time.perf_counter()
        for _, r in extract_many(images, voc.feature):
            assert not isinstance(r, Exception), r
        return time.perf_counter() - t

    with Database.create(db_path.with_name(db_path.name + "-warm"), voc) as db:
        db.add(images[:1], show_progress=False)  # load numba's kernels (0.3 s, once a process) first
    before = bare()
    t = time.perf_counter()
    with Database.create(db_path, voc) as db:
        db.add(images, show_progress=False)
    add = time.perf_counter() - t
    after = bare()
    extraction = (before + after) / 2
    with Database.open(db_path) as db:
        features = sum(r["n_features"] for r in db.rows())
    kp_bytes = sum(p.stat().st_size for p in (db_path / "data").glob("kp-*"))
    return {"images": len(images), "features": features,
            "keypoint_bytes_per_feature": round(kp_bytes / features, 1), "add_s": round(add, 2),
            "extract_s": round(extraction, 2),
            "add_images_per_s": round(len(images) / add, 2),
            "extract_images_per_s": round(len(images) / extraction, 2),
            "add_rate_vs_extraction": round(extraction / add, 3)}


def in_process(db: Database, queries: list[str], repeats: int = 1) -> dict:
    """Per-stage timings of each query, OpenCV's default SIFT beside them (both ``repeats``
    times, interleaved: each query's median)."""
    sift = cv2.SIFT_create()
    config = QueryConfig()
    times: dict[str, list[float]] = {k: [] for k in ("reference", *STAGES, "whole")}
    for q in queries:
        data = Path(q).read_bytes()
        t = time.perf_counter()
        gray = decode(data, q, db.vocabulary.feature.max_pixels)
        times["decode"].append((time.perf_counter() - t) * 1e3)
        ref, ours = [], []
        for _ in range(repeats):  # interleaved, each query's median: the machine's speed drifts
            t = time.perf_counter()
            sift.detectAndCompute(gray, None)
            ref.append((time.perf_counter() - t) * 1e3)
            t = time.perf_counter()
            feats = extract_gray(gray, db.vocabulary.feature, q)
            ours.append((time.perf_counter() - t) * 1e3)
        times["reference"].append(statistics.median(ref))
        times["extract"].append(statistics.median(ours))
        stages: dict[str, float] = {}
        db.query(feats, config, timings=stages)
        for k in STAGES[2:]:
            times[k].append(stages.get(k, 0.0))
        t = time.perf_counter()
        db.query(q, config)
        times["whole"].append((time.perf_counter() - t) * 1e3)
    out = {k: summary(v) for k, v in times.items()}
    ref = out["reference"]["median"]
    extraction = [d + e for d, e in zip(times["decode"], times["extract"], strict=True)]
    out["extraction"] = summary(extraction)
    out["extraction_vs_reference"] = round(out["extraction"]["median"] / ref, 3)
    out["whole_vs_reference"] = round(out["whole"]["median"] / ref, 3)
    return out


async def _post_all(url: str, queries: list[bytes], clients: int) -> dict:
    latencies: list[float] = []
    errors: list[str] = []
    limits = httpx.Limits(max_connections=clients + 1)
    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as c:

        async def client(k: int) -> None:
            for data in queries[k::clients]:
                t = time.perf_counter()
                r = await c.post("/api/query", files={"image": ("q.jpg", data)})
                if r.status_code == 200:
                    latencies.append((time.perf_counter() - t) * 1e3)
                else:
                    errors.append(f"{r.status_code} {r.text[:200]}")

        await c.post("/api/query", files={"image": ("q.jpg", queries[0])})  # warm the server
        t0 = time.perf_counter()
        await asyncio.gather(*(client(k) for k in range(clients)))
        wall = time.perf_counter() - t0
    return {"clients": clients, "queries": len(latencies), "errors": len(errors), **summary(latencies),
            "queries_per_s": round(len(latencies) / wall, 2)}


def served(db_path: Path, queries: list[str], clients: list[int]) -> list[dict]:
    """The queries through ``vocabtree serve`` with each number of clients."""
    key = db_path.parent / f"{db_path.name}.key"
    key.write_text(KEY + "\n")
    proc, url = start_server(db_path, key)
    try:
        blobs = [Path(q).read_bytes() for q in queries]
        return [asyncio.run(_post_all(url, blobs, k)) for k in clients]
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(HERE.parents[1] / "shared" / "data"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clients", type=int, nargs="+", default=[1, 4])
    p.add_argument("--repeats", type=int, default=3, help="extractions of each query (and of the reference)")
    p.add_argument("--first-octave", type=int, choices=(-1, 0), default=-1,
                   help="the vocabularies' SIFT first octave (FeatureConfig.first_octave; docs/tuning.md)")
    p.add_argument("--json", help="also write the figures to this file")
    args = p.parse_args()
    os.environ.pop("VOCABTREE_FEATURE_CACHE", None)
    out: dict = {"versions": versions(), "cores": os.cpu_count(), "seed": args.seed,
                 "first_octave": args.first_octave}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (images, queries) in protocols(Path(args.data)).items():
            print(f"{name}: training and adding {len(images)} images ...", flush=True)
            voc = Vocabulary.train(images, config=TreeConfig(seed=args.seed), show_progress=False,
                                   feature=FeatureConfig(first_octave=args.first_octave))
            db_path = Path(tmp) / name
            row: dict = {"ingest": ingest(db_path, voc, images)}
            with Database.open(db_path) as db:
                in_process(db, queries[:4])  # warm: numba's kernels, the keypoint cache
                row["query"] = in_process(db, queries, args.repeats)
            row["served"] = served(db_path, queries, args.clients)
            out[name] = row
            q = row["query"]
            print(f"  extraction {q['extraction']['median']} ms = {q['extraction_vs_reference']} x OpenCV "
                  "SIFT "
                  f"({q['reference']['median']} ms); whole query {q['whole']['median']} ms = "
                  f"{q['whole_vs_reference']} x; add {row['ingest']['add_rate_vs_extraction']} x the bare "
                  "extraction rate", flush=True)
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
