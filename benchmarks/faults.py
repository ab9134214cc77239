"""The cluster under faults: ``vocabtree serve DB --dask tcp://...`` over a 3-shard ukb56+d, a real
``dask scheduler`` and 3 ``dask worker --no-nanny`` processes (a killed worker stays dead, as a lost
node does), 8 query clients and 1 uploader for ``--duration`` seconds, on 127.0.0.1 only.

    python benchmarks/faults.py [--data ../shared/data] [--replicas 1 2] [--duration 120]
                                [--kill-at 40] [--join-at 80] [--scheduler] [--json OUT] [--record]

For each ``--replicas`` R: one worker is ``kill -9``ed at ``--kill-at`` s and a new one started at
``--join-at`` s. With ``--scheduler`` also a run where the scheduler and every worker are killed at
``--kill-at`` and a new scheduler (same port) and 3 workers started 5 s later. Reports per run: the
queries answered and failed (status other than 200), when failures began and ended (the outage),
a timeline of 5 s buckets, the uploads (an upload answered 503 is sent again after its
Retry-After, as a client does) and whether any is lost or listed twice, and at the end whether the
served rankings of the 56 UKBench queries equal those of the same database opened in one process.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from record import publish, stamped
from serve import ENV, KEY, free_port, start_server

from vocabtree import open_database, runtime

BIN = Path(sys.executable).parent
WORKERS = 3


def vocabtree(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "vocabtree.cli", "--no-progress", "-q", *args], check=True, env=ENV)


def sharded_ukb(work: Path, data: Path, name: str) -> Path:
    """ukb56+d in 3 shards at ``work / name`` (a depth-4 tree, seed 0), and the API key file."""
    (work / "key").write_text(KEY + "\n")
    ukb, dis = data / "ukbench56" / "images", data / "distractors"
    vocabtree("train", str(ukb), str(dis), "-o", str(work / "v.vtv"), "--depth", "4", "--seed", "0")
    vocabtree("add", str(work / name), str(ukb), str(dis), "--vocab", str(work / "v.vtv"), "--shards", "3")
    return work / name


def scheduler(port: int) -> subprocess.Popen:
    proc = subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                             "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(300):
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return proc
        except OSError:
            time.sleep(0.2)
    raise SystemExit("the scheduler did not start")


#: The workers' environment: Dask's statistical profiler off, as docs/distributed.md advises for a
#: long-running service. It keeps the last ``distributed.admin.low-level-log-length`` (1,000)
#: one-second profiles, so that a worker grows for its first 17 minutes whatever it runs (+2 to
#: +6 % between minutes 5 and 12 of a soak, the worker's own memory flat; benchmarks/soak.py).
WORKER_ENV = {**ENV, "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False"}


def worker(address: str) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "dask"), "worker", address, "--nthreads", "1", "--no-dashboard",
                             "--host", "127.0.0.1", "--no-nanny"], env=WORKER_ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def killed(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.send_signal(signal.SIGKILL)
        p.wait()


async def load(url: str, queries: list[bytes], uploads: list[Path], args, faults) -> dict:
    """The clients for ``args.duration`` seconds, ``faults(t)`` called as time passes."""
    events: list[tuple[float, int]] = []  # (seconds since the start, status) of every query
    uploaded: dict[str, int] = {}
    upload_errors: list[str] = []
    t0 = time.monotonic()
    stop = t0 + args.duration
    async with httpx.AsyncClient(base_url=url, timeout=120,
                                 limits=httpx.Limits(max_connections=args.clients + 2)) as client:

        async def query_client(k: int) -> None:
            i = k
            while time.monotonic() < stop:
                try:
                    r = await client.post("/api/query", params={"verify": "false"},
                                          files={"image": ("q.jpg", queries[i % len(queries)])})
                    status = r.status_code
                except httpx.HTTPError:
                    status = 0
                events.append((time.monotonic() - t0, status))
                if status != 200:
                    await asyncio.sleep(0.2)  # a client backs off a little
                i += args.clients

        async def uploader() -> None:
            for path in uploads:
                while time.monotonic() < stop:
                    r = await client.post("/api/images", headers={"Authorization": f"Bearer {KEY}"},
                                          files=[("images", (path.name, path.read_bytes()))])
                    if r.status_code == 200:
                        body = r.json()
                        ids = body.get("ids") or [d["id"] for d in body.get("duplicates", [])]
                        uploaded[path.name] = ids[0] if ids else -1
                        break
                    if r.status_code != 503:
                        upload_errors.append(f"{path.name}: {r.status_code} {r.text[:200]}")
                        break
                    await asyncio.sleep(float(r.headers.get("Retry-After", 1)))
                if time.monotonic() >= stop:
                    return

        async def scheduled() -> None:
            while time.monotonic() < stop:
                await asyncio.to_thread(faults, time.monotonic() - t0)
                await asyncio.sleep(0.1)

        await asyncio.gather(uploader(), scheduled(), *(query_client(k) for k in range(args.clients)))
        listed = (await client.get("/api/images", params={"limit": 1000})).json()["images"]
    return {"events": events, "uploaded": uploaded, "upload_errors": upload_errors, "listed": listed}


def figures(res: dict, fault_at: float, args) -> dict:
    events = res["events"]
    failed = [t for t, s in events if s != 200]
    names = [r["path"] for r in res["listed"]]
    uploads = res["uploaded"]
    buckets = [{"from_s": b, "ok": sum(1 for t, s in events if b <= t < b + 5 and s == 200),
                "failed": sum(1 for t, s in events if b <= t < b + 5 and s != 200)}
               for b in range(0, int(args.duration), 5)]
    return {
        "queries": len(events), "failed_queries": len(failed),
        "failed_statuses": sorted({s for _, s in events if s != 200}),
        "first_failure_s": round(failed[0], 2) if failed else None,
        "last_failure_s": round(failed[-1], 2) if failed else None,
        "outage_after_fault_s": round(failed[-1] - fault_at, 2) if failed else 0.0,
        "uploads": len(uploads), "uploads_lost": sum(1 for n in uploads if n not in names),
        "uploads_listed_twice": sum(1 for n in uploads if names.count(n) > 1),
        "upload_errors": res["upload_errors"][:5], "timeline": buckets,
    }


def rankings(url: str, images: list[Path]) -> list[list]:
    out = []
    for p in images:
        r = httpx.post(f"{url}/api/query", params={"verify": "false"},
                       files={"image": ("q.jpg", p.read_bytes())}, timeout=120)
        out.append([(h["path"], h["score"]) for h in r.json()["results"]])
    return out


def local_rankings(db: Path, images: list[Path]) -> list[list]:
    with open_database(db) as local:
        return [[(h.path, h.score) for h in local.query(str(p), verify=False)] for p in images]


def same_ranking(a: list, b: list) -> bool:
    """The same images in the same order, scores equal to the digits an answer carries."""
    return [p for p, _ in a] == [p for p, _ in b] and all(abs(x - y) <= 1e-5 for (_, x), (_, y)
                                                          in zip(a, b, strict=True))


def run_one(base: Path, work: Path, data: Path, replicas: int, scheduler_restart: bool, args) -> dict:
    db = work / "db"
    shutil.rmtree(db, ignore_errors=True)
    shutil.copytree(base, db)
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = {"scheduler": scheduler(port), "workers": [worker(address) for _ in range(WORKERS)]}
    from dask.distributed import Client

    with Client(address, timeout=60) as c:
        c.wait_for_workers(WORKERS, timeout=120)
    server, url = start_server(db, work / "key", "--dask", address, "--replicas", str(replicas))
    ukb = sorted((data / "ukbench56" / "images").glob("*.jpg"))
    uploads = sorted((data / "landmarks" / "images").glob("*.jpg")) + \
        sorted((data / "corridor" / "query").glob("*"))[:60]
    done: set[str] = set()

    def faults(t: float) -> None:
        if t >= args.kill_at and "kill" not in done:
            done.add("kill")
            if scheduler_restart:
                killed([procs["scheduler"], *procs["workers"]])
            else:
                killed([procs["workers"].pop(0)])
            print(f"  {t:.1f} s: killed", file=sys.stderr)
        restart_at = args.kill_at + 5 if scheduler_restart else args.join_at
        if t >= restart_at and "join" not in done:
            done.add("join")
            if scheduler_restart:
                procs["scheduler"] = scheduler(port)
                procs["workers"] = [worker(address) for _ in range(WORKERS)]
            else:
                procs["workers"].append(worker(address))
            print(f"  {t:.1f} s: started again", file=sys.stderr)

    try:
        res = asyncio.run(load(url, [p.read_bytes() for p in ukb], uploads, args, faults))
        served = rankings(url, ukb)
    finally:
        server.terminate()
        _, err = server.communicate(timeout=60)
        killed([procs["scheduler"], *procs["workers"]])
    out = {"replicas": replicas, "scheduler_restart": scheduler_restart, **figures(res, args.kill_at, args)}
    same = [same_ranking(a, b) for a, b in zip(served, local_rankings(db, ukb), strict=True)]
    out["rankings_equal_one_process"] = f"{sum(same)} of {len(same)}"
    out["server_tracebacks"] = err.count("Traceback")
    if args.server_log:
        with open(args.server_log, "a") as log:
            print(f"===== replicas {replicas}{', scheduler restarted' if scheduler_restart else ''}",
                  err, sep="\n", file=log)
    return out


def main() -> None:
    runtime.configure()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--replicas", type=int, nargs="+", default=[1, 2])
    p.add_argument("--duration", type=float, default=120.0)
    p.add_argument("--kill-at", type=float, default=40.0)
    p.add_argument("--join-at", type=float, default=80.0)
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--scheduler", action="store_true", help="also a run with the scheduler restarted")
    p.add_argument("--json", help="also write the figures to this file")
    p.add_argument("--server-log", help="append each run's server log (stderr) to this file")
    p.add_argument("--record", action="store_true", help="write the rows into docs/benchmarks.json")
    args = p.parse_args()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        base = sharded_ukb(work, args.data, "base")
        plans = [(r, False) for r in args.replicas] + ([(1, True)] if args.scheduler else [])
        for replicas, restart in plans:
            print(f"replicas {replicas}{', scheduler restarted' if restart else ''}", file=sys.stderr)
            runs.append(run_one(base, work, args.data, replicas, restart, args))
            print(json.dumps({k: v for k, v in runs[-1].items() if k != "timeline"}), file=sys.stderr)
    rows = [stamped({"protocol": "cluster faults",
                     "system": f"serve --dask, 3 shards, --replicas {r['replicas']}"
                               + (", scheduler restarted" if r["scheduler_restart"] else ""),
                     **{k: v for k, v in r.items() if k != "timeline"}}) for r in runs]
    publish(runs, args.json, rows if args.record else None)

if __name__ == "__main__":
    main()
