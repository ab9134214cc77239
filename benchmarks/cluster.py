"""Distributed against local, side by side in one run: ``add`` (images/s) and ``query`` through
Dask actors over shards (ms a query), on the same images and vocabulary, feature cache off.

    python benchmarks/cluster.py [--data ../shared/data] [--workers 2] [--shards 3] [--json F]

Rows: the ``add`` command locally (threads) and with ``--dask local:N`` (the cluster's start and
stop counted); ``Database.add`` alone, locally and with warmed-up workers (the rate of a long
ingestion); ``query`` of every UKBench image (wall time a query, process start included) on the
plain database, on the sharded one, and on the sharded one through Dask actors.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from vocabtree import runtime
from vocabtree.versions import versions

ENV = {k: v for k, v in os.environ.items() if k != "VOCABTREE_FEATURE_CACHE"}


def vocabtree(*args: str) -> tuple[float, str]:
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "vocabtree.cli", "--no-progress", *args],
                         capture_output=True, text=True, check=True, env=ENV)
    return time.perf_counter() - t, out.stdout


def add_only(db: Path, images: list[str], vocab: Path, workers: int | None) -> float:
    """Seconds of ``Database.add`` alone in a fresh process: locally (``workers`` None) or with a
    running local cluster whose workers are warmed up (what a long ingestion sees)."""
    code = f"""
import time, vocabtree as vt
from contextlib import nullcontext
from vocabtree.distributed import connect, dask_extract
with (connect("local:{workers}") if {workers!r} else nullcontext()) as c:
    db = vt.Database.create({str(db)!r}, {str(vocab)!r})
    ex = None
    if c is not None:
        ex = dask_extract(c, db.vocabulary, db.config.beam)
        list(ex({images[:8]!r}, db.vocabulary.feature, None, None))
    t = time.perf_counter()
    db.add({images!r}, extract=ex)
    print(time.perf_counter() - t)
    db.close()
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=ENV)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--shards", type=int, default=3)
    p.add_argument("--json", help="also write the figures to this file")
    args = p.parse_args()
    data = Path(args.data)
    ukb = sorted(str(x) for x in (data / "ukbench56" / "images").glob("*.jpg"))
    sources = [str(data / "ukbench56" / "images"), str(data / "distractors")]
    dask = f"local:{args.workers}"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        vocabtree("train", *sources, "-o", str(tmp / "v.vtv"), "--depth", "4", "--seed", "0")
        voc = ("--vocab", str(tmp / "v.vtv"))
        t_local, _ = vocabtree("add", str(tmp / "local"), *sources, *voc)
        t_dask, _ = vocabtree("add", str(tmp / "dask"), *sources, *voc, "--dask", dask)
        images = json.loads(vocabtree("info", str(tmp / "local"))[1])["images"]
        listed = [r.split(None, 3)[3] for r in vocabtree("list", str(tmp / "local"))[1].splitlines()]
        t_alone = add_only(tmp / "alone", listed, tmp / "v.vtv", None)
        t_warm = add_only(tmp / "warm", listed, tmp / "v.vtv", args.workers)
        vocabtree("add", str(tmp / "sharded"), *sources, *voc, "--shards", str(args.shards))
        q_plain, _ = vocabtree("query", str(tmp / "local"), *ukb, "--json", "--no-verify")
        q_sharded, _ = vocabtree("query", str(tmp / "sharded"), *ukb, "--json", "--no-verify")
        q_dask, _ = vocabtree("query", str(tmp / "sharded"), *ukb, "--json", "--no-verify", "--dask", dask)
    figures = {
        "images": images, "workers": args.workers, "shards": args.shards, "cores": os.cpu_count(),
        "add_local_images_per_s": round(images / t_local, 2),
        "add_dask_images_per_s": round(images / t_dask, 2),
        "add_dask_cost_over_local": round(t_dask / t_local - 1, 3),
        "add_only_local_images_per_s": round(images / t_alone, 2),
        "add_only_dask_warm_images_per_s": round(images / t_warm, 2),
        "add_only_dask_cost_over_local": round(t_warm / t_alone - 1, 3),
        "query_plain_ms": round(q_plain * 1000 / len(ukb), 1),
        "query_sharded_ms": round(q_sharded * 1000 / len(ukb), 1),
        "query_dask_ms": round(q_dask * 1000 / len(ukb), 1),
    }
    figures["versions"] = versions()  # what the figures were measured with
    print(json.dumps(figures, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
