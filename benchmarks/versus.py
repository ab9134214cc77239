"""A query's stages against another checkout of vocabtree, in one sitting: paired rounds.

    python benchmarks/versus.py --other ../old/src [--data ../shared/data] [--set landmarks|ukbench]
                                [--seed 0] [--rounds 12] [--json FILE]

``--other``: the ``src`` folder of another checkout (for example ``git worktree add ../old REV``).
One database is built with this checkout (landmarks+d: the 23 landmarks, the 56 UKBench images
and the distractors; ukbench: the 56 UKBench images and the distractors; default tree, ``--seed``)
and both checkouts open it, each in a process of its own that extracts its query images' features
once (the landmarks, or the UKBench images) and then queries with them, features given, default
settings (verified, expanded), timing each stage (``timings=``). The two take turns query by
query, in alternating order, ``--rounds`` times over the queries, so that each pair of timings is
taken within milliseconds (this machine's speed varies 2x within minutes). Reported: per-stage
medians over every query of each side, the ratio of those medians (this checkout's over the
other's), and the median and interquartile range over the queries of each query's ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
STAGES = ("quantize", "score", "embed", "verify", "expand")


def worker(db_path: str, listing: str) -> None:
    """One side: extract the queries' features, then one pass of queries for each line read,
    answered with their stage timings (only APIs every checkout has)."""
    import vocabtree as vt
    from vocabtree.features.views import extract_views

    db = vt.Database.open(db_path)
    feats = [extract_views(p, db.vocabulary.feature, 0) for p in Path(listing).read_text().split("\n") if p]
    for f in feats:  # compile the kernels, warm the caches
        db.query(f)
    print("ready", flush=True)
    for line in sys.stdin:
        t: dict[str, float] = {}
        db.query(feats[int(line)], timings=t)
        print(json.dumps(t), flush=True)


def build(data: Path, which: str, seed: int, tmp: Path) -> tuple[Path, list[str]]:
    """The database and its query images."""
    import vocabtree as vt
    from vocabtree.features import list_images

    ukb = list_images([data / "ukbench56" / "images"])
    dis = list_images([data / "distractors"])
    queries = list_images([data / "landmarks" / "images"]) if which == "landmarks" else ukb
    images = (queries if which == "landmarks" else []) + ukb + dis
    voc = vt.Vocabulary.train(images, vt.TreeConfig(seed=seed), show_progress=False)
    with vt.Database.create(tmp / "db", voc) as db:
        db.add(images, show_progress=False)
    return tmp / "db", queries


def compare(other: Path, db: Path, queries: list[str], rounds: int, tmp: Path) -> dict:
    listing = tmp / "queries.txt"
    listing.write_text("\n".join(queries))
    sides = {}
    for name, src in (("this", HERE.parents[1] / "src"), ("other", other)):
        env = dict(os.environ, PYTHONPATH=str(Path(src).resolve()))
        p = subprocess.Popen([sys.executable, str(HERE), "--worker", str(db), str(listing)], env=env,
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=tmp)
        if p.stdout is None or p.stdout.readline().strip() != "ready":
            raise SystemExit(f"versus.py: the {name} checkout ({src}) did not start")
        sides[name] = p
    # query by query, the two sides in turn (which goes first alternates): pairs of timings
    # taken within milliseconds of each other
    times: dict[str, list[list[dict]]] = {n: [[] for _ in queries] for n in sides}
    for r in range(rounds):
        for k in range(len(queries)):
            for name in (("this", "other") if (r + k) % 2 == 0 else ("other", "this")):
                p = sides[name]
                p.stdin.write(f"{k}\n")
                p.stdin.flush()
                times[name][k].append(json.loads(p.stdout.readline()))
    for p in sides.values():
        p.stdin.close()
        p.wait()
    result: dict = {"queries": len(queries), "rounds": rounds}
    for name in sides:
        every = [t for per in times[name] for t in per]
        result[name] = {f"{s}_ms_median": round(float(np.median([t.get(s, 0.0) for t in every])), 2)
                        for s in STAGES} | {"total_ms_median": round(float(np.median(
                            [sum(t.values()) for t in every])), 2)}

    def cost(t: dict, stage: str) -> float:
        return sum(t.values()) if stage == "total" else t.get(stage, 0.0)

    for s in ("verify", "total"):
        # each query's median over the rounds, this checkout's over the other's
        ratios = [np.median([cost(t, s) for t in a]) / np.median([cost(t, s) for t in b])
                  for a, b in zip(times["this"], times["other"], strict=True)
                  if np.median([cost(t, s) for t in b]) > 0]
        iqr = [round(float(q), 3) for q in np.percentile(ratios, [25, 75])]
        result[f"{s}_ratio"] = {"of_medians": round(result["this"][f"{s}_ms_median"]
                                                    / result["other"][f"{s}_ms_median"], 3),
                                "per_query_median": round(float(np.median(ratios)), 3), "per_query_iqr": iqr}
    return result


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        return worker(sys.argv[2], sys.argv[3])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--other", type=Path, required=True, metavar="SRC")
    p.add_argument("--data", type=Path, default=HERE.parents[2] / "shared" / "data")
    p.add_argument("--set", choices=("landmarks", "ukbench"), default="landmarks")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rounds", type=int, default=12)
    p.add_argument("--json", type=Path, metavar="FILE")
    args = p.parse_args()
    if not (args.other / "vocabtree" / "__init__.py").is_file():
        raise SystemExit(f"versus.py: {args.other}: not a checkout's src folder (no vocabtree/ in it)")
    from vocabtree.versions import versions

    with tempfile.TemporaryDirectory() as tmp:
        db, queries = build(args.data, args.set, args.seed, Path(tmp))
        out = {"set": args.set, "seed": args.seed, "other": str(args.other),
               **compare(args.other, db, queries, args.rounds, Path(tmp)), "versions": versions()}
    text = json.dumps(out, indent=1)
    if args.json:
        args.json.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
