"""Sequence queries across traversals on the corridor, and the cost of the sequence step.

    python benchmarks/sequences.py [--data ../shared/data] [--seeds 0 1 2] [--plot OUT.png] [--json]

- **figures**: the real CLI, ``vocabtree evaluate vpr --ref corridor/ref --query corridor/query
  --gt ... --sequence N --seed S --json`` for each seed, with the query traversal as it is, reversed
  (``--reverse``) and with every 2nd frame dropped (``--every 2``): the single-image and sequence
  recall@1 and recall at 100 % precision, and their seed means. ``--plot`` draws the first
  seed's precision-recall curves (``evaluate --plot``).
- **cost**: a reference traversal of ``--reference`` frames (default 999: the corridor's 111 ref
  frames driven 9 times, each lap shifted by a few pixels and brightened a little, as
  benchmarks/loops.py builds its long sequence), the 111 query frames in order; per frame, on the
  same features, interleaved: the single-image query (``Database.query``, defaults) and
  ``SequenceMatcher.process`` (which runs that query too); the sequence step is the difference
  (it includes verifying a match the single query did not try); again without verification.
  Medians and p95 in ms.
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
from loops import lap
from record import per_seed, record, stamped

from vocabtree import Database, SequenceMatcher, Vocabulary, runtime
from vocabtree.config import FeatureConfig, QueryConfig, SequenceConfig, default
from vocabtree.features import decode, extract_gray, list_images
from vocabtree.versions import versions

LENGTH = default(SequenceConfig, "length")
DRIVES = {"forward": [], "reversed": ["--reverse"], "every 2nd frame": ["--every", "2"]}


def evaluate(c: Path, seed: int, length: int, extra: list[str], plot: str | None) -> dict:
    cmd = [sys.executable, "-m", "vocabtree.cli", "--no-progress", "evaluate", "vpr", "--ref", str(c / "ref"),
           "--query", str(c / "query"), "--gt", str(c / "ground_truth.json"), "--sequence", str(length),
           "--seed", str(seed), "--json", *extra, *(["--plot", plot] if plot else [])]
    r = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)
    s = r["sequence"]
    return {"single_recall@1": r["recall@1"], "single_recall@100%precision": r["recall@100%precision"],
            "sequence_recall@1": s["recall@1"], "sequence_recall@100%precision": s["recall@100%precision"],
            "sequence_pr_auc": s["pr_auc"]}


def figures(c: Path, seeds: list[int], length: int, plot: str | None) -> dict:
    out = {}
    for drive, extra in DRIVES.items():
        runs = {s: evaluate(c, s, length, extra, plot if (s == seeds[0] and not extra) else None)
                for s in seeds}
        keys = runs[seeds[0]]
        out[drive] = {"seeds": runs, "mean": {k: round(statistics.mean(r[k] for r in runs.values()), 4)
                                              for k in keys}}
    return out


def cost(c: Path, n_reference: int) -> dict:
    refs, queries = list_images([c / "ref"]), list_images([c / "query"])
    feature = FeatureConfig()
    grays = [decode(Path(p).read_bytes(), p) for p in refs]
    laps = -(-n_reference // len(refs))
    reference = [extract_gray(lap(g, k), feature) for k in range(laps) for g in grays][:n_reference]
    voc = Vocabulary.train([f.descriptors for f in reference[: len(refs)]], feature=feature,
                           show_progress=False)
    db = Database.memory(voc)
    db.add_features(reference, [f"lap{i // len(refs)}/{i % len(refs)}" for i in range(len(reference))])
    feats = [extract_gray(decode(Path(p).read_bytes(), p), feature) for p in queries]
    out: dict = {"reference_frames": len(reference), "query_frames": len(feats)}
    for verify in (True, False):
        out["verified" if verify else "without_verification"] = timed(db, feats, QueryConfig(verify=verify))
    return out


def timed(db: Database, feats: list, query: QueryConfig) -> dict:
    """Per frame, interleaved: the single-image query, and the matcher's process (that query and
    the sequence step: scores against the reference, paths, evidence, the match's verification)."""
    matcher = SequenceMatcher(db, SequenceConfig(), query)
    matcher.process(feats[0])  # compiled and warm
    matcher = SequenceMatcher(db, SequenceConfig(), query)
    single, whole = [], []
    for f in feats:
        t = time.perf_counter()
        db.query(f, query)
        single.append((time.perf_counter() - t) * 1e3)
        t = time.perf_counter()
        matcher.process(f)
        whole.append((time.perf_counter() - t) * 1e3)

    def stats(x) -> dict:
        return {"median": round(float(np.median(x)), 2), "p95": round(float(np.percentile(x, 95)), 2)}

    return {"single_query_ms": stats(single), "sequence_process_ms": stats(whole),
            "sequence_step_ms": stats(np.subtract(whole, single))}


def sequence_rows(out: dict) -> list[dict]:
    """The record's rows: each drive's seed means and per-seed recall@1, and the step's cost."""
    name, recalls = f"vocabtree --sequence {out['length']}", ("single_recall@1", "sequence_recall@1")
    rows = [stamped({"protocol": "corridor sequences", "system": f"{name}, {drive}", **r["mean"],
                     "per_seed": per_seed(list(r["seeds"].values()), recalls),
                     "seeds": list(r["seeds"])})
            for drive, r in out.get("figures", {}).items()]
    c = out.get("cost", {})
    for mode in ("verified", "without_verification"):
        if mode in c:
            rows.append(stamped({"protocol": "corridor sequences", "system": f"the sequence step, {mode}",
                                 "reference_frames": c["reference_frames"],
                                 **{f"{k}_{q}": v[q] for k, v in c[mode].items()
                                    for q in ("median", "p95")}}))
    return rows


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--length", type=int, default=LENGTH, help="frames of a sequence")
    p.add_argument("--reference", type=int, default=999, help="reference frames of the cost run (0: none)")
    p.add_argument("--no-figures", action="store_true", help="only the cost run")
    p.add_argument("--plot", metavar="OUT.png", help="precision-recall curves of the first seed")
    p.add_argument("--json", action="store_true")
    p.add_argument("--record", action="store_true", help="write the rows into docs/benchmarks.json")
    args = p.parse_args()
    c = args.data / "corridor"
    out: dict = {"length": args.length}
    if args.reference:
        out["cost"] = cost(c, args.reference)
    if not args.no_figures:
        out["figures"] = figures(c, args.seeds, args.length, args.plot)
    out["versions"] = versions()
    if args.record:
        record(sequence_rows(out))
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
