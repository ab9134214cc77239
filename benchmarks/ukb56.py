"""The ukb56+d protocol through the real CLI: train, add, query --top 4, N-S score per seed.

Database and vocabulary: the 56 UKBench images plus all distractors; every UKBench image is a query;
N-S score = mean number of the query's group (file index // 4) in the top 4, the query included.

    python benchmarks/ukb56.py [--data ../shared/data] [--seeds 0 1 2] [--depth 6] [--verify]

Scores are of ``query --no-verify``; with ``--verify`` each database is also queried with
``query --verify`` (the default of ``query``) and both scores are given.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from vocabtree import runtime
from vocabtree.versions import versions


def vocabtree(*args: str) -> str:
    out = subprocess.run([sys.executable, "-m", "vocabtree.cli", "--no-progress", *args],
                         capture_output=True, text=True, check=True)
    return out.stdout


def group(path: str) -> int | None:
    m = re.search(r"ukbench(\d+)\.jpg$", path)
    return int(m.group(1)) // 4 if m else None


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--depth", default="6")
    p.add_argument("--feature", default="sift")
    p.add_argument("--verify", action="store_true", help="also score query --verify")
    args = p.parse_args()
    ukb = f"{args.data}/ukbench56/images"
    dis = f"{args.data}/distractors"
    runs = {"--no-verify": [], "--verify": []} if args.verify else {"--no-verify": []}
    for seed in args.seeds:
        with tempfile.TemporaryDirectory() as tmp:
            voc = f"{tmp}/v.vtv"
            vocabtree("train", ukb, dis, "-o", voc, "--depth", args.depth, "--seed", str(seed),
                      "--feature", args.feature)
            vocabtree("add", f"{tmp}/db", ukb, dis, "--vocab", voc)
            for flag, scores in runs.items():
                lines = vocabtree("query", f"{tmp}/db", ukb, "--top", "4", "--json", flag).splitlines()
                scores.append(ns_score(lines))
                print(f"seed {seed} {flag[2:]}: N-S {scores[-1]:.4f} over "
                      f"{len(lines)} queries", file=sys.stderr)
    out = {"protocol": "ukb56+d", "feature": args.feature, "depth": args.depth, "seeds": args.seeds,
           "ns_scores": runs["--no-verify"], "ns_score_mean": round(statistics.mean(runs["--no-verify"]), 4)}
    if args.verify:
        out.update({"ns_scores_verified": runs["--verify"],
                    "ns_score_verified_mean": round(statistics.mean(runs["--verify"]), 4)})
    out["versions"] = versions()  # what the figures were measured with
    print(json.dumps(out))


def ns_score(lines: list[str]) -> float:
    """Mean number of the query's group among its results (``--top 4``)."""
    total = 0
    for line in lines:
        r = json.loads(line)
        g = group(r["query"])
        total += sum(group(h["path"]) == g for h in r["results"])
    return total / len(lines)


if __name__ == "__main__":
    main()
