"""A soak of ``vocabtree serve --dask``: queries, uploads and deletes for ``--minutes`` (default 30)
over a 3-shard ukb56+d held by a real ``dask scheduler`` and 2 workers (Dask's statistical profiler
off, ``faults.WORKER_ENV``), on 127.0.0.1 only.

    python benchmarks/soak.py [--data ../shared/data] [--minutes 30] [--clients 4] [--json OUT] [--record]

Four query clients ask the UKBench images in turn; one writer uploads the landmark photos and
corridor frames one at a time and deletes every second upload a little later, round after round
(a deleted image comes back as a new upload in the next round). Every 30 s the resident memory
of the server and of each worker is sampled. Reports the errors (any status but 200), the memory
growth after the first 5 minutes (last sample over the 5-minute one), and at the end whether every
live upload is found as its own best match and every deleted one is gone.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from pathlib import Path

import httpx
from faults import KEY, killed, scheduler, sharded_ukb, worker
from record import publish, stamped
from serve import free_port, start_server

from vocabtree import runtime

WORKERS = 2


def rss_mb(pid: int) -> float:
    """A process's resident memory (MB), from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


async def soak(url: str, queries: list[bytes], uploads: list[Path], pids: dict[str, int], args) -> dict:
    errors: list[str] = []
    answered = 0
    live: dict[str, int] = {}  # upload name -> id
    deleted: list[int] = []
    memory: list[dict] = []
    t0 = time.monotonic()
    stop = t0 + args.minutes * 60
    auth = {"Authorization": f"Bearer {KEY}"}
    async with httpx.AsyncClient(base_url=url, timeout=120) as client:

        async def asker(k: int) -> None:
            nonlocal answered
            i = k
            while time.monotonic() < stop:
                r = await client.post("/api/query", params={"verify": "false"},
                                      files={"image": ("q.jpg", queries[i % len(queries)])})
                if r.status_code == 200:
                    answered += 1
                else:
                    errors.append(f"query: {r.status_code} {r.text[:200]}")
                i += args.clients

        async def writer() -> None:
            round_ = 0
            while time.monotonic() < stop:
                for n, path in enumerate(uploads):
                    if time.monotonic() >= stop:
                        return
                    name = f"r{round_}-{path.name}"
                    r = await client.post("/api/images", headers=auth,
                                          files=[("images", (name, path.read_bytes()))])
                    ids = r.json().get("ids", []) if r.status_code == 200 else []
                    if r.status_code != 200:
                        errors.append(f"upload {name}: {r.status_code} {r.text[:200]}")
                    elif ids:
                        live[name] = ids[0]
                    if n % 2 and ids:  # every second upload is deleted a little later
                        await asyncio.sleep(0.5)
                        d = await client.delete(f"/api/images/{ids[0]}", headers=auth)
                        if d.status_code == 200:
                            deleted.append(live.pop(name))
                        else:
                            errors.append(f"delete {ids[0]}: {d.status_code} {d.text[:200]}")
                round_ += 1

        async def sampler() -> None:
            while time.monotonic() < stop:
                memory.append({"t_s": round(time.monotonic() - t0), **{k: round(rss_mb(p), 1)
                                                                       for k, p in pids.items()}})
                await asyncio.sleep(30)

        await asyncio.gather(writer(), sampler(), *(asker(k) for k in range(args.clients)))
        missing = []
        for name, i in live.items():  # every live upload is its own best match
            path = next(p for p in uploads if name.endswith("-" + p.name))
            r = await client.post("/api/query", params={"top": 1, "verify": "false"},
                                  files={"image": (name, path.read_bytes())})
            if r.status_code != 200 or r.json()["results"][0]["id"] != i:
                missing.append(name)
        still = [i for i in deleted if (await client.get(f"/api/images/{i}")).status_code != 404]
    return {"answered": answered, "errors": errors, "live": len(live), "deleted": len(deleted),
            "missing": missing, "not_gone": still, "memory": memory}


def growth(memory: list[dict], after_s: float) -> dict[str, float]:
    """Each process's last resident memory over its first sample at or after ``after_s``."""
    base = next((m for m in memory if m["t_s"] >= after_s), memory[0])
    last = memory[-1]
    return {k: round(last[k] / base[k] - 1, 3) for k in last if k != "t_s" and base[k]}


def main() -> None:
    runtime.configure()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--json", help="also write the figures to this file")
    p.add_argument("--record", action="store_true", help="write the row into docs/benchmarks.json")
    args = p.parse_args()
    ukb = args.data / "ukbench56" / "images"
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        db = sharded_ukb(work, args.data, "db")
        port = free_port()
        address = f"tcp://127.0.0.1:{port}"
        procs = [scheduler(port), *(worker(address) for _ in range(WORKERS))]
        from dask.distributed import Client

        with Client(address, timeout=60) as c:
            c.wait_for_workers(WORKERS, timeout=120)
        server, url = start_server(db, work / "key", "--dask", address)
        pids = {"server": server.pid, **{f"worker{k}": w.pid for k, w in enumerate(procs[1:])}}
        uploads = sorted((args.data / "landmarks" / "images").glob("*.jpg")) + \
            sorted((args.data / "corridor" / "query").glob("*.jpg"))[:40]
        try:
            res = asyncio.run(soak(url, [q.read_bytes() for q in sorted(ukb.glob("*.jpg"))], uploads, pids,
                                   args))
        finally:
            server.terminate()
            _, err = server.communicate(timeout=60)
            killed(procs)
    out = {"minutes": args.minutes, "queries": res["answered"], "errors": len(res["errors"]),
           "first_errors": res["errors"][:5], "uploads_live": res["live"], "deleted": res["deleted"],
           "uploads_not_found": len(res["missing"]), "deletes_not_gone": len(res["not_gone"]),
           "memory_growth_after_5_min": growth(res["memory"], 300), "memory_mb": res["memory"],
           "server_tracebacks": err.count("Traceback")}
    summary = {k: v for k, v in out.items() if k != "memory_mb"}
    row = stamped({"protocol": "soak", "system": f"serve --dask, 3 shards, {WORKERS} workers, {args.clients} "
                   "query clients + a writer", **summary})
    publish(out, args.json, [row] if args.record else None)
    print(json.dumps(summary), file=sys.stderr)

if __name__ == "__main__":
    main()
