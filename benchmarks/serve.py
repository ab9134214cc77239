"""A bounded load test of ``vocabtree serve``, on 127.0.0.1 only.

K query clients post UKBench images to ``/api/query`` as fast as answers come (verified with
``--verify``, else not), for ``--duration`` seconds (and at most ``--max-queries``), while one
client uploads new images (landmarks and corridor frames, at most ``--max-uploads``). Reports
p50/p95/p99 latency, throughput and errors, checks at the end that every uploaded image is
listed and is its own best match, and compares the throughput with ``vocabtree query``'s batch
rate on the same images in one process.

    python benchmarks/serve.py [--data ../shared/data] [--clients 8] [--duration 60] [--db DB] [--verify]

Without ``--db`` the ukb56+d database (depth 4, seed 0) is built first. The server gets a copy,
so the given database is never changed. The feature cache is switched off for every process.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from record import record, stamped

from vocabtree import runtime
from vocabtree.versions import versions

KEY = "benchmark-key"
ENV = {k: v for k, v in os.environ.items() if k != "VOCABTREE_FEATURE_CACHE"}


def vocabtree(*args: str) -> str:
    return subprocess.run([sys.executable, "-m", "vocabtree.cli", "--no-progress", "-q", *args],
                          capture_output=True, text=True, check=True, env=ENV).stdout


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(db: Path, key_file: Path, *flags: str) -> tuple[subprocess.Popen, str]:
    """``vocabtree serve DB`` (with ``flags``) on a free port, once it answers its health route."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "vocabtree.cli", "serve", str(db), "--port", str(port),
                             "--api-key-file", str(key_file), *flags], env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"the server did not start: {proc.stderr.read()}")
        try:
            if httpx.get(f"{url}/api/health", timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            time.sleep(0.3)
    proc.terminate()
    raise SystemExit("the server did not answer within 120 s")


def percentile(values: list[float], q: float) -> float:
    if len(values) < 2:
        return values[0]
    return statistics.quantiles(values, n=100, method="inclusive")[int(q) - 1]


async def load(url: str, queries: list[bytes], uploads: list[Path], args) -> dict:
    latencies: list[float] = []
    errors: list[str] = []
    uploaded: list[tuple[int, Path]] = []
    stop = time.monotonic() + args.duration
    limits = httpx.Limits(max_connections=args.clients + 2)
    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as client:

        async def query_client(k: int) -> None:
            i = k
            while time.monotonic() < stop and len(latencies) + len(errors) < args.max_queries:
                t = time.perf_counter()
                try:
                    r = await client.post("/api/query", params={"verify": str(args.verify).lower()},
                                          files={"image": ("q.jpg", queries[i % len(queries)])})
                    if r.status_code == 200:
                        latencies.append((time.perf_counter() - t) * 1000)
                    else:
                        errors.append(f"{r.status_code} {r.text[:200]}")
                except httpx.HTTPError as e:
                    errors.append(repr(e))
                i += args.clients

        async def uploader() -> None:
            for path in uploads[: args.max_uploads]:
                if time.monotonic() >= stop:
                    break
                r = await client.post("/api/images", headers={"Authorization": f"Bearer {KEY}"},
                                      files=[("images", (path.name, path.read_bytes()))])
                body = r.json()
                if r.status_code != 200:
                    errors.append(f"upload {path.name}: {r.status_code} {body}")
                uploaded.extend((i, path) for i in body.get("ids", []))

        t0 = time.perf_counter()
        await asyncio.gather(uploader(), *(query_client(k) for k in range(args.clients)))
        wall = time.perf_counter() - t0
        lost = []
        for i, path in uploaded:  # every upload is listed and is its own best match
            meta = await client.get(f"/api/images/{i}")
            best = await client.post("/api/query", params={"top": 1, "verify": "false"},
                                     files={"image": (path.name, path.read_bytes())})
            if meta.status_code != 200 or best.json()["results"][0]["id"] != i:
                lost.append(path.name)
    return {"latencies": latencies, "errors": errors, "uploaded": len(uploaded), "lost": lost, "wall": wall}


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    p.add_argument("--db", help="database to serve (a copy is served); default: build ukb56+d")
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--max-queries", type=int, default=20_000)
    p.add_argument("--max-uploads", type=int, default=400)
    p.add_argument("--verify", action="store_true",
                   help="the clients' queries verified (the service's default query); else not")
    p.add_argument("--json", help="also write the figures to this file")
    p.add_argument("--record", action="store_true", help="write the row into docs/benchmarks.json")
    args = p.parse_args()
    data = Path(args.data)
    ukb = sorted((data / "ukbench56" / "images").glob("*.jpg"))
    uploads = sorted((data / "landmarks" / "images").rglob("*.jpg"))
    uploads += sorted((data / "corridor").rglob("*.jpg"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.db is None:
            print("building ukb56+d (depth 4, seed 0) ...", flush=True)
            sources = [str(data / "ukbench56" / "images"), str(data / "distractors")]
            vocabtree("train", *sources, "-o", str(tmp / "v.vtv"), "--depth", "4", "--seed", "0")
            vocabtree("add", str(tmp / "built"), *sources, "--vocab", str(tmp / "v.vtv"))
            args.db = str(tmp / "built")
        t = time.perf_counter()
        vocabtree("query", args.db, *map(str, ukb), "--json", "--verify" if args.verify else "--no-verify")
        cli_rate = len(ukb) / (time.perf_counter() - t)
        shutil.copytree(args.db, tmp / "served")
        (tmp / "key").write_text(KEY + "\n")
        proc, url = start_server(tmp / "served", tmp / "key")
        try:
            res = asyncio.run(load(url, [q.read_bytes() for q in ukb], uploads, args))
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    lat = res["latencies"]
    figures = {
        "clients": args.clients, "verified": args.verify, "duration_s": round(res["wall"], 1),
        "queries": len(lat),
        "errors": len(res["errors"]), "uploads": res["uploaded"], "lost_uploads": len(res["lost"]),
        "p50_ms": round(percentile(lat, 50), 1), "p95_ms": round(percentile(lat, 95), 1),
        "p99_ms": round(percentile(lat, 99), 1), "throughput_qps": round(len(lat) / res["wall"], 2),
        "cli_batch_qps": round(cli_rate, 2), "cores": os.cpu_count(),
    }
    figures["throughput_vs_cli"] = round(figures["throughput_qps"] / figures["cli_batch_qps"], 3)
    figures["versions"] = versions()  # what the figures were measured with
    print(json.dumps(figures, indent=2))
    for e in res["errors"][:5]:
        print("error:", e)
    if res["lost"]:
        print("lost uploads:", ", ".join(res["lost"][:10]))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    if args.record:
        system = f"vocabtree serve, {args.clients} query clients + 1 uploader{', verified' * args.verify}"
        record([stamped({"protocol": "serve", "system": system,
                         **{k: v for k, v in figures.items() if k != "versions"}})])


if __name__ == "__main__":
    main()
