"""The benchmark suite: accuracy protocols on ../shared/data with vocabtree and its peers side by
side, plus the vocabulary and scale benchmarks. Writes docs/benchmarks.md and docs/benchmarks.json.

    python benchmarks/run.py [--data ../shared/data] [--seeds 0 1 2] [--no-peers] [--no-scale]

Peers are optional: OpenCV's BOW needs only OpenCV (already a dependency); pycolmap is measured
when it is installed (``pip install pycolmap``) and reported as missing otherwise.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from record import METRICS, record, stamped  # noqa: E402

from vocabtree import eval as ev  # noqa: E402
from vocabtree import runtime  # noqa: E402
from vocabtree.config import QueryConfig, TreeConfig  # noqa: E402

PROTOCOLS = {
    "ukb56+d": lambda d: ev.ukbench(d / "ukbench56" / "images", [d / "distractors"]),
    "corridor": lambda d: ev.vpr(d / "corridor" / "ref", d / "corridor" / "query",
                                 d / "corridor" / "ground_truth.json"),
    "landmarks+d": lambda d: ev.groups(d / "landmarks" / "images", d / "landmarks" / "gt.json",
                                       [d / "ukbench56" / "images", d / "distractors"]),
}


def summarise(name: str, system: str, settings: dict, runs: list[dict], seeds) -> dict:
    """One table row: the mean of each figure over the seeds, and the per-seed accuracy."""
    row = {"protocol": name, "system": system, "settings": {**settings, "seed": list(seeds)}}
    for k in METRICS[name] + ["train_s", "add_ms", "query_ms", "feat_ms"]:
        vals = [r[k] for r in runs if r.get(k) is not None]
        if vals:
            row[k] = statistics.mean(vals)
    row["per_seed"] = {k: [r.get(k) for r in runs] for k in METRICS[name]}
    return row


def run_vocabtree(name, protocol, seeds, verify: bool) -> dict:
    """vocabtree's row: without verification (as the peers), or with its default verification."""
    query = QueryConfig(verify=verify)
    runs = [ev.run(protocol, ev.Settings(tree=TreeConfig(seed=s), query=query)) for s in seeds]
    row = summarise(name, "vocabtree, verified" if verify else "vocabtree", runs[0]["settings"], runs, seeds)
    return row


def run_peer(module: str, name: str, protocol, seeds) -> dict:
    """A peer over the same seeds as vocabtree (its k-means is seeded too)."""
    try:
        peer = __import__(f"peers.{module}", fromlist=["rank"])
        results = [peer.rank(protocol.database, protocol.queries, seed=s) for s in seeds]
    except ImportError as e:
        return {"protocol": name, "system": module.replace("_vt", "").replace("_", "-"),
                "status": f"missing ({e})"}
    except Exception as e:  # a peer's failure is reported in the table, not fatal to the suite
        traceback.print_exc()
        return {"protocol": name, "system": module, "status": f"failed ({type(e).__name__}: {e})"}
    runs = []
    for res in results:
        m = ev.metrics(protocol, res["rankings"], res["top1"])
        runs.append({**m, **{k: res[k] for k in ("train_s", "add_ms", "query_ms", "feat_ms")}})
    return {**summarise(name, peer.NAME, results[0]["settings"], runs, seeds)}


def run_script(script: str, *args: str) -> dict:
    out = subprocess.run([sys.executable, str(HERE / script), *args, "--json"], capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=HERE.parents[1] / "shared" / "data")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--no-peers", action="store_true")
    p.add_argument("--no-scale", action="store_true")
    p.add_argument("--out", type=Path, default=HERE.parent / "docs")
    args = p.parse_args()
    t0 = time.perf_counter()
    rows = []
    for name, layout in PROTOCOLS.items():
        protocol = layout(args.data)
        for verify in (False, True):
            print(f"{name}: vocabtree{', verified' if verify else ''}", file=sys.stderr)
            rows.append(run_vocabtree(name, protocol, args.seeds, verify))
        if not args.no_peers:
            for peer in ("opencv_bow", "pycolmap_vt"):
                print(f"{name}: {peer}", file=sys.stderr)
                rows.append(run_peer(peer, name, protocol, args.seeds))
    if not args.no_scale:
        print("vocabulary and scale benchmarks", file=sys.stderr)
        rows.append({"protocol": "vocabulary", **run_script(
            "quantize.py", "--images", str(args.data / "ukbench56" / "images"),
            str(args.data / "distractors"))})
        rows.append({"protocol": "scale", **run_script("scale.py")})
    minutes = round((time.perf_counter() - t0) / 60)
    rows = [stamped({**r, "run_minutes": minutes}) for r in rows]
    record(rows, args.out / "benchmarks.json")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
