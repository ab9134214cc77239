"""One index for every layout, checked end to end (a benchmark, not a test: it takes minutes).

ukb56+d (the default tree, seed 0) is built through the real CLI as one database and as 3 shards
with the same vocabulary. Then ``vocabtree serve`` runs (uvicorn, 127.0.0.1) on the plain database,
on the sharded one, on the sharded one with ``--dask local:2``, and with ``--dask`` at a real
``dask scheduler`` with two ``dask worker`` processes; every one of the 56 UKBench images is posted
to ``/api/query`` of each, plain and verified, and the answers are compared with the plain
database's: ids, order, verification and scores (relative 1e-5). Last, ``update-vocab --seed 1``
runs on a copy of each database: the N-S score and the ``query --json`` lines of the two are
compared::

    python benchmarks/layouts.py [--data ../shared/data] [--json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np

from vocabtree import runtime
from vocabtree.versions import versions

BIN = Path(sys.executable).parent


def cli(*args: object) -> str:
    out = subprocess.run([sys.executable, "-m", "vocabtree.cli", "--no-progress", *map(str, args)],
                         capture_output=True, text=True, check=True)
    return out.stdout


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(port: int, proc: subprocess.Popen, seconds: float = 180) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(proc.stderr.read() if proc.stderr else "exited")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            time.sleep(0.3)
    raise RuntimeError(f"nothing listens on {port}")


@contextmanager
def served(db: Path, *extra: str):
    """``vocabtree serve DB`` on a free port; its base URL."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "vocabtree.cli", "serve", str(db), "--port", str(port),
                             *extra], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(port, proc)
        yield f"http://127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(timeout=60)


@contextmanager
def scheduler():
    """A real ``dask scheduler`` and two single-threaded ``dask worker`` processes on 127.0.0.1."""
    port = free_port()
    procs = [subprocess.Popen([BIN / "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        wait_for(port, procs[0])
        procs += [subprocess.Popen([BIN / "dask", "worker", f"tcp://127.0.0.1:{port}", "--nthreads", "1",
                                    "--no-dashboard", "--host", "127.0.0.1"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(2)]
        from dask.distributed import Client

        with Client(f"tcp://127.0.0.1:{port}", timeout=60) as c:
            c.wait_for_workers(2, timeout=120)
        yield f"tcp://127.0.0.1:{port}"
    finally:
        for p in procs[::-1]:
            p.terminate()
            p.wait(timeout=60)


def answers(url: str, images: list[Path], verify: bool) -> list[list[tuple]]:
    """(id, path, score, inliers, verified) of the top 10 of every query."""
    out = []
    with httpx.Client(base_url=url, timeout=300) as client:
        for img in images:
            r = client.post("/api/query", params={"top": 10, "verify": str(verify).lower()},
                            files={"image": (img.name, img.read_bytes(), "image/jpeg")})
            r.raise_for_status()
            out.append([(h["id"], h["path"], h["score"], h.get("inliers"), h.get("verified"))
                        for h in r.json()["results"]])
    return out


def compare(a: list[list[tuple]], b: list[list[tuple]]) -> dict:
    """Whether ids, paths, order and verification are equal, and the largest relative score gap."""
    def but_scores(x: list[list[tuple]]) -> list:
        return [[(i, p, n, v) for i, p, _, n, v in q] for q in x]

    same = but_scores(a) == but_scores(b)
    sa, sb = (np.array([s for q in x for _, _, s, _, _ in q]) for x in (a, b))
    gap = float(np.max(np.abs(sa - sb) / np.maximum(np.abs(sb), 1e-12))) if same and len(sa) else None
    return {"same_ids_order_verification": same, "max_relative_score_gap": gap,
            "within_1e-5": bool(same and gap is not None and gap <= 1e-5)}


def ns_score(lines: list[str]) -> float:
    def group(path: str) -> int | None:
        name = Path(path).name
        return int(name[7:12]) // 4 if name.startswith("ukbench") else None

    rows = [json.loads(line) for line in lines]
    return sum(sum(group(h["path"]) == group(r["query"]) for h in r["results"][:4]) for r in rows) / len(rows)


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    ukb, dis = args.data / "ukbench56" / "images", args.data / "distractors"
    images = sorted(ukb.glob("*.jpg"))
    out: dict = {"queries": len(images), "versions": versions()}
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        cli("train", ukb, dis, "-o", t / "v.vtv", "--seed", "0")
        cli("add", t / "one", ukb, dis, "--vocab", t / "v.vtv")
        cli("add", t / "three", ukb, dis, "--vocab", t / "v.vtv", "--shards", "3")
        reference = {}
        with served(t / "one") as url:
            for verify in (False, True):
                reference[verify] = answers(url, images, verify)
        layouts = {"sharded": (), "dask local:2": ("--dask", "local:2")}
        for name, extra in layouts.items():
            with served(t / "three", *extra) as url:
                out[name] = {("verified" if v else "plain"): compare(answers(url, images, v), reference[v])
                             for v in (False, True)}
            print(f"{name}: {out[name]}", file=sys.stderr)
        with scheduler() as address, served(t / "three", "--dask", address) as url:
            out["dask scheduler + 2 workers"] = {("verified" if v else "plain"):
                                                 compare(answers(url, images, v), reference[v])
                                                 for v in (False, True)}
        print(f"scheduler: {out['dask scheduler + 2 workers']}", file=sys.stderr)
        updated = {}
        for name in ("one", "three"):
            shutil.copytree(t / name, t / f"{name}-updated")
            t0 = time.perf_counter()
            cli("update-vocab", t / f"{name}-updated", "--seed", "1")
            lines = cli("query", t / f"{name}-updated", *images, "--top", "10", "--json").splitlines()
            updated[name] = {"update_s": round(time.perf_counter() - t0, 1), "ns_score": ns_score(lines),
                             "lines": lines}
        out["update-vocab"] = {"ns_score_one": updated["one"]["ns_score"],
                               "ns_score_three_shards": updated["three"]["ns_score"],
                               "same_query_json": updated["one"]["lines"] == updated["three"]["lines"],
                               "seconds_one": updated["one"]["update_s"],
                               "seconds_three_shards": updated["three"]["update_s"]}
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
