"""Vocabulary update: a database whose vocabulary was trained elsewhere, retrained on what it stores.

    python benchmarks/update.py [--data ../shared/data] [--seeds 0 1 2] [--depth 6] [--json]

Per seed, through the real CLI: a vocabulary trained on the distractors alone; a database of the 56
UKBench images + the distractors made with it; N-S score (every UKBench image queries, top 4, the
query included); ``vocabtree update-vocab DB --seed S``; N-S again. For comparison, the N-S of a
database whose vocabulary was trained on the database's images (the ukb56+d protocol). While the
update runs, queries are issued by another process (``vocabtree query``, one image at a time): each
must succeed. Reported: the three N-S scores per seed and their means, the update's time, the
queries answered during it.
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

from ukb56 import ns_score

from vocabtree import runtime
from vocabtree.versions import versions

CLI = [sys.executable, "-m", "vocabtree.cli", "--no-progress"]


def vocabtree(*args: str) -> str:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, check=True).stdout


def ns(db: str, ukb: str) -> float:
    return ns_score(vocabtree("query", db, ukb, "--top", "4", "--json", "--no-verify").splitlines())


def during(update: subprocess.Popen, db: str, probe: str) -> tuple[int, int]:
    """Queries issued while ``update`` runs: (answered, failed)."""
    ok = failed = 0
    while update.poll() is None:
        r = subprocess.run([*CLI, "query", db, probe, "--top", "4", "--json", "--no-verify"],
                           capture_output=True, text=True)
        ok, failed = (ok + 1, failed) if r.returncode == 0 and r.stdout.strip() else (ok, failed + 1)
    return ok, failed


def one_seed(seed: int, depth: str, ukb: str, dis: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        vocabtree("train", dis, "-o", f"{tmp}/d.vtv", "--depth", depth, "--seed", str(seed))
        vocabtree("add", f"{tmp}/db", ukb, dis, "--vocab", f"{tmp}/d.vtv")
        before = ns(f"{tmp}/db", ukb)
        t0 = time.perf_counter()
        upd = subprocess.Popen([*CLI, "update-vocab", f"{tmp}/db", "--seed", str(seed)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        answered, failed = during(upd, f"{tmp}/db", f"{ukb}/ukbench00000.jpg")
        if upd.wait() != 0:
            raise SystemExit(upd.stderr.read())
        seconds = time.perf_counter() - t0
        after = ns(f"{tmp}/db", ukb)
        vocabtree("train", ukb, dis, "-o", f"{tmp}/own.vtv", "--depth", depth, "--seed", str(seed))
        vocabtree("add", f"{tmp}/own", ukb, dis, "--vocab", f"{tmp}/own.vtv")
        own = ns(f"{tmp}/own", ukb)
    return {"seed": seed, "ns_before": before, "ns_after": after, "ns_trained_on_db": own,
            "update_s": round(seconds, 1), "queries_during": answered, "queries_failed": failed}


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--depth", default="6")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    ukb, dis = f"{a.data}/ukbench56/images", f"{a.data}/distractors"
    runs = []
    for s in a.seeds:
        runs.append(one_seed(s, a.depth, ukb, dis))
        print(json.dumps(runs[-1]), file=sys.stderr)
    out = {"runs": runs, **{f"mean_{k}": round(statistics.mean(r[k] for r in runs), 4)
                            for k in ("ns_before", "ns_after", "ns_trained_on_db")}, "versions": versions()}
    print(json.dumps(out, indent=2) if a.json else
          f"N-S before {out['mean_ns_before']:.3f}, after update-vocab {out['mean_ns_after']:.3f}, "
          f"trained on the database {out['mean_ns_trained_on_db']:.3f} (means over seeds {a.seeds})")


if __name__ == "__main__":
    main()
