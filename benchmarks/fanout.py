"""The fan-out of a sharded query on Dask: the same ukb56+d split into K shards (1, 4, 16, 64), each
held by an actor on a local cluster's workers, against the same K shards opened in this process
(the shards' own threads), interleaved query by query on the same features (extraction apart).

    python benchmarks/fanout.py [--data ../shared/data] [--shards 1 4 16 64] [--workers 2]
                                [--verify] [--idf images|vocabulary] [--json OUT] [--record]

Per K: query latency median / p95 through Dask and in process, and Dask's share of the median
(what the actors' round trips, the serialisation and the scheduler add: the difference over the
Dask median). The shards are tiny (93 images over K), so a shard's own work is small and what
grows with K is the fan-out itself. Then, in process: the time to open the K shards and the
postings their norms were computed from, and after another writer adds one image to one shard,
the open reader's refresh and first query (time, postings read). With ``--idf vocabulary`` the
shards are weighed by their vocabulary's word weights and score alone (docs/distributed.md).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from record import publish, stamped

from vocabtree import QueryConfig, kernels, open_database, runtime
from vocabtree.config import IDF_SOURCES, IndexConfig, default
from vocabtree.distributed import connect
from vocabtree.features import decode, extract_gray

ENV = {k: v for k, v in os.environ.items() if k != "VOCABTREE_FEATURE_CACHE"}


def vocabtree(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "vocabtree.cli", "--no-progress", "-q", *args], check=True, env=ENV)


def stats(ms: list[float]) -> dict:
    return {"median": round(statistics.median(ms), 2), "p95": round(float(np.percentile(ms, 95)), 2)}


def fan_out(db: Path, client, features: list, query: QueryConfig) -> dict:
    """Interleaved, each query through Dask then in process; the first of each warms up."""
    here, there = [], []
    with open_database(db) as local, open_database(db, dask=client) as held:
        local.query(features[0], query)
        held.query(features[0], query)
        for f in features:
            t = time.perf_counter()
            held.query(f, query)
            there.append((time.perf_counter() - t) * 1e3)
            t = time.perf_counter()
            local.query(f, query)
            here.append((time.perf_counter() - t) * 1e3)
    d, p = stats(there), stats(here)
    return {"dask_ms": d, "in_process_ms": p,
            "dask_share_of_median": round((d["median"] - p["median"]) / d["median"], 3)}


#: Postings the norms were computed from in this process (counted by :func:`counted`).
READ = {"postings": 0}


def counted() -> None:
    """Count the postings every norm computation reads (the block and the dense kernels)."""
    for name, arg in (("accumulate_norms", 1), ("accumulate_norms_dense", 1)):
        real = getattr(kernels, name)

        def wrapped(*a, _real=real, _arg=arg):
            READ["postings"] += int(a[_arg].size)
            return _real(*a)

        setattr(kernels, name, wrapped)


def reopening(db: Path, image: Path, feature, query: QueryConfig) -> dict:
    """In process: opening the K shards (ms, postings read), then one image added to one shard
    by another writer and the open reader's refresh and first query (ms, postings read)."""
    READ["postings"] = 0
    t = time.perf_counter()
    reader = open_database(db)
    out = {"open_ms": round((time.perf_counter() - t) * 1e3, 1), "open_postings_read": READ["postings"],
           "postings": reader.info()["postings"]}
    with open_database(db, writable=True) as writer:
        writer.add([str(image)], show_progress=False)
    f = extract_gray(decode(image.read_bytes(), image), feature)
    READ["postings"] = 0
    t = time.perf_counter()
    reader.refresh()
    reader.query(f, query)
    out |= {"first_query_after_upload_ms": round((time.perf_counter() - t) * 1e3, 1),
            "first_query_postings_read": READ["postings"]}
    reader.close()
    return out


def main() -> None:
    runtime.configure()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--shards", type=int, nargs="+", default=[1, 4, 16, 64])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--verify", action="store_true", help="verified queries (default: bag of words)")
    p.add_argument("--idf", choices=IDF_SOURCES, default=default(IndexConfig, "idf"), help="the shards' idf")
    p.add_argument("--json", help="also write the figures to this file")
    p.add_argument("--record", action="store_true", help="write the rows into docs/benchmarks.json")
    args = p.parse_args()
    counted()
    ukb, dis = args.data / "ukbench56" / "images", args.data / "distractors"
    query = QueryConfig(verify=args.verify)
    rows = []
    with tempfile.TemporaryDirectory() as tmp, connect(f"local:{args.workers}") as client:
        work = Path(tmp)
        vocabtree("train", str(ukb), str(dis), "-o", str(work / "v.vtv"), "--depth", "4", "--seed", "0")
        from vocabtree import Vocabulary

        feature = Vocabulary.load(work / "v.vtv").feature
        features = [extract_gray(decode(q.read_bytes(), q), feature) for q in sorted(ukb.glob("*.jpg"))]
        for k in args.shards:
            db = work / f"db{k}"
            vocabtree("add", str(db), str(ukb), str(dis), "--vocab", str(work / "v.vtv"), "--shards", str(k),
                      "--idf", args.idf)
            row = {"shards": k, "workers": args.workers, "queries": len(features), "verify": args.verify,
                   "idf": args.idf,
                   **fan_out(db, client, features, query),
                   **reopening(db, sorted((args.data / "landmarks" / "images").glob("*.jpg"))[0], feature,
                               query)}
            print(json.dumps(row), file=sys.stderr)
            rows.append(row)
    weighed = "" if args.idf == default(IndexConfig, "idf") else f", idf {args.idf}"
    publish(rows, args.json, [stamped({"protocol": "fan-out", "system": f"{r['shards']} shards on "
                                       f"{r['workers']} local Dask workers{weighed}", **r}) for r in rows]
            if args.record else None)

if __name__ == "__main__":
    main()
