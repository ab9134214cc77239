"""The same route in another season (``../shared/data/conditions``): vocabtree and a SeqSLAM peer in
one run.

    python benchmarks/seasons.py [--data ../shared/data] [--sets nordland stromovka] [--seeds 0 1 2]
                                 [--json OUT.json]

- **vocabtree**: the real CLI, ``vocabtree evaluate vpr --ref ref --query query --gt gt.json
  --sequence N --seed S --json`` with ``--whole only`` (whole-image descriptors, docs/conditions.md)
  for each seed, and once as it was before them (the bag of words alone, seed 0): single-image and
  sequence recall@1, recall at 100 % precision, the sequence step's cost (the sequence answer's
  milliseconds less the single query's) and the bytes a database image holds for the stage.
- **SeqSLAM** (``benchmarks/peers/seqslam.py``, written from Milford & Wyeth 2012) on the same
  frames, online, over the same sequence length.

Sequence lengths: Nordland 10 frames, Stromovka 5 (its 101 places are far apart).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from peers import seqslam
from record import per_seed, record, stamped

from vocabtree import runtime
from vocabtree.eval.metrics import precision_recall
from vocabtree.features import list_images
from vocabtree.features.whole import hog_length
from vocabtree.versions import versions

LENGTHS = {"nordland": 10, "stromovka": 5}
RECALLS = ("single_recall@1", "sequence_recall@1")


def vocabtree_run(d: Path, length: int, seed: int, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "vocabtree.cli", "--no-progress", "evaluate", "vpr", "--ref", str(d / "ref"),
           "--query", str(d / "query"), "--gt", str(d / "gt.json"), "--sequence", str(length),
           "--seed", str(seed), "--json", *extra]
    t = time.perf_counter()
    r = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)
    s = r["sequence"]
    steps = [f["step_ms"] for f in s["per_frame"] if "step_ms" in f]
    return {"single_recall@1": r["recall@1"], "single_recall@100%precision": r["recall@100%precision"],
            "sequence_recall@1": s["recall@1"], "sequence_recall@100%precision": s["recall@100%precision"],
            "sequence_step_ms_median": round(statistics.median(steps), 3),
            "frame_ms_median": round(statistics.median(f["ms"] for f in s["per_frame"]), 2),
            "add_ms": r["add_ms"],
            "wall_s": round(time.perf_counter() - t, 1)}


def peer_run(d: Path, length: int) -> dict:
    refs, queries = list_images([d / "ref"]), list_images([d / "query"])
    gt = {int(k): set(v) for k, v in json.loads((d / "gt.json").read_text()).items()}
    ref_no = [int(Path(p).stem) for p in refs]
    truth = [gt[int(Path(q).stem)] for q in queries]
    r = seqslam.run(refs, queries, length=length)
    single = [ref_no[j] in t for j, t in zip(r["single"], truth, strict=True)]
    seq = [ref_no[j] in t for j, t in zip(r["sequence"], truth, strict=True)]
    pr = precision_recall(r["sequence_score"], seq)
    return {"single_recall@1": float(np.mean(single)), "sequence_recall@1": float(np.mean(seq)),
            "sequence_recall@100%precision": pr["recall_at_100_precision"],
            "sequence_ms": r["sequence_ms"], "feat_ms": r["feat_ms"]}


def season_rows(out: dict) -> list[dict]:
    """The record's rows: each set's whole-image mode (seed means, per seed), the bag of words
    alone and SeqSLAM."""
    rows = []
    for name, r in out["sets"].items():
        seeds = r["whole"]["seeds"]
        rows += [stamped({"protocol": name, "system": "vocabtree --whole only", "length": r["length"],
                          **r["whole"]["mean"], "per_seed": per_seed(list(seeds.values()), RECALLS),
                          "seeds": [int(k) for k in seeds],
                          "bytes_per_image": out["whole_bytes_per_image"]["sift tree, branching 10"]}),
                 stamped({"protocol": name, "system": "vocabtree, bag of words", "length": r["length"],
                          **r["bag_of_words"]}),
                 stamped({"protocol": name, "system": "seqslam", "length": r["length"], **r["peer_seqslam"]})]
    return rows


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    ap.add_argument("--sets", nargs="+", default=list(LENGTHS), choices=list(LENGTHS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--record", action="store_true", help="write the rows into docs/benchmarks.json")
    args = ap.parse_args()
    out: dict = {"versions": versions(), "sets": {}}
    for name in args.sets:
        d = Path(args.data) / "conditions" / name
        length = LENGTHS[name]
        row: dict = {"length": length, "peer_seqslam": peer_run(d, length)}
        print(f"{name}: seqslam {row['peer_seqslam']}", flush=True)
        row["bag_of_words"] = vocabtree_run(d, length, 0, [])
        print(f"{name}: bag of words {row['bag_of_words']}", flush=True)
        runs = [vocabtree_run(d, length, s, ["--whole", "only"]) for s in args.seeds]
        for s, r in zip(args.seeds, runs, strict=True):
            print(f"{name}: whole, seed {s}: {r}", flush=True)
        row["whole"] = {"seeds": dict(zip(map(str, args.seeds), runs, strict=True)),
                        "mean": {k: round(float(np.mean([r[k] for r in runs])), 4) for k in runs[0]}}
        out["sets"][name] = row
    out["whole_bytes_per_image"] = {"sift tree, branching 10": hog_length() + 100 * 128,
                                    "binary tree (HOG only)": hog_length()}
    if args.record:
        record(season_rows(out))
    text = json.dumps(out, indent=1)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
