"""Loop-closure benchmark on the corridor sequence: precision-recall, and time per frame.

    python benchmarks/loops.py [--data ../shared/data] [--json]

The sequence is corridor/ref frames 0-110 followed by corridor/query frames 0-110 (222 frames). A
loop at query frame k is correct when its match is a ref frame in k's ground-truth list; any
other loop (within the first traversal, or to an earlier query frame) is wrong. Recall = correct
loops / 111 query frames.

- **defaults**: the real CLI, ``vocabtree loops @list --json`` (SIFT, vocabulary trained on the
  first 100 frames);
- **sweep**: the same detector through the API on the same features, as ``min_score`` varies;
- **ORB timing**: ``vocabtree loops`` with ``--feature orb``, median ms a frame (features,
  quantisation, query, checks, add: everything but decoding).
- **FAB-MAP**: ``vocabtree loops --method fabmap`` with SIFT and ORB (precision, recall, the share
  of first-traversal frames with ``p_new >= 0.9``, ms a frame), and its sweep over ``min_p``;
  ``--pr-plot OUT.png`` draws both sweeps as precision-recall curves.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from vocabtree import Vocabulary
from vocabtree.config import FeatureConfig, LoopConfig, default
from vocabtree.features import Features, frames, list_images
from vocabtree.loops import LoopDetector, sample_idf
from vocabtree.loops.pipeline import extracted
from vocabtree.versions import versions

TRAIN_FRAMES = default(LoopConfig, "train_frames")


def vocabtree(*args: str) -> list[dict]:
    out = subprocess.run([sys.executable, "-m", "vocabtree.cli", "--no-progress", *args],
                         capture_output=True, text=True, check=True)
    return [json.loads(line) for line in out.stdout.splitlines()]


def score(loops: list[tuple[int, int]], n_ref: int, n_query: int, gt: dict[int, set[int]]) -> dict:
    correct = sum(f >= n_ref and m < n_ref and m in gt.get(f - n_ref, set()) for f, m in loops)
    return {"loops": len(loops), "correct": correct,
            "precision": round(correct / len(loops), 4) if loops else None,
            "recall": round(correct / n_query, 4)}


def pr_plot(sweep: list[dict], fab: list[dict], path: str) -> None:
    """Precision against recall of the default detector (min_score) and FAB-MAP (min_p)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for rows, label, key in ((sweep, "default (sequence, min_score)", "min_score"),
                             (fab, "FAB-MAP (min_p)", "min_p")):
        pts = [(r["recall"], r["precision"], r[key]) for r in rows if r["precision"] is not None]
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=label)
        for x, y, t in pts:
            ax.annotate(f"{t:g}", (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("recall (correct loops / 111 query frames)")
    ax.set_ylabel("precision")
    ax.set_xlim(0, max(0.6, max(r["recall"] for r in sweep + fab) + 0.05))
    ax.set_ylim(0, 1.05)
    ax.set_title("corridor, SIFT, loops with verification")
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--json", action="store_true")
    p.add_argument("--pr-plot", metavar="OUT.png", help="precision-recall of both detectors' sweeps")
    args = p.parse_args()
    c = args.data / "corridor"
    refs, queries = list_images([c / "ref"]), list_images([c / "query"])
    gt = {int(k): set(v) for k, v in json.loads((c / "ground_truth.json").read_text()).items()}
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        lst = Path(tmp) / "sequence.txt"
        lst.write_text("\n".join(refs + queries) + "\n")
        rows = vocabtree("loops", f"@{lst}", "--json")
        loops = [(r["frame"], r["match"]) for r in rows if "frame" in r]
        out["defaults"] = {**score(loops, len(refs), len(queries), gt), **rows[-1]["summary"]}
        rows = vocabtree("loops", f"@{lst}", "--json", "--feature", "orb")
        out["orb"] = {**score([(r["frame"], r["match"]) for r in rows if "frame" in r],
                              len(refs), len(queries), gt), **rows[-1]["summary"]}
        # the sweep: features once, the detector once per threshold
        cfg = FeatureConfig()  # extracted as `vocabtree loops` extracts them
        feats = [f for _, f, _ in extracted(frames(f"@{lst}", 1), cfg) if isinstance(f, Features)]
        voc = Vocabulary.train([f.descriptors for f in feats[:TRAIN_FRAMES]], feature=cfg,
                               show_progress=False)
        idf = sample_idf(voc, feats[:TRAIN_FRAMES])
        sweep = []
        for t in (1.0, 1.2, 1.4, 1.5, 1.6, 1.7, 1.8, 2.0, 2.2, 2.5):
            det = LoopDetector(voc, dataclasses.replace(LoopConfig(), min_score=t), idf=idf)
            found = [(r.loop.frame, r.loop.match) for r in map(det.process, feats) if r.loop]
            sweep.append({"min_score": t, **score(found, len(refs), len(queries), gt)})
        out["sweep"] = sweep
        out["sift_features_per_frame_median"] = statistics.median(len(f) for f in feats)
        for kind in ("sift", "orb"):
            rows = vocabtree("loops", f"@{lst}", "--json", "--all-frames", "--method", "fabmap",
                             "--feature", kind)
            frames_ = [r for r in rows if "frame" in r]
            first = [r["p_new"] >= 0.9 for r in frames_ if r["frame"] < len(refs)]
            found = [(r["frame"], r["match"]) for r in frames_ if "match" in r]
            out[f"fabmap_{kind}"] = {
                **score(found, len(refs), len(queries), gt),
                "first_traversal_p_new_0.9": round(sum(first) / len(first), 3), **rows[-1]["summary"]}
        fab = []
        for t in (0.04, 0.06, 0.08, 0.1, 0.12, 0.14, 0.2):  # a run each: an accepted loop steers
            det_cfg = dataclasses.replace(  # the continuity stage of the frames after it
                LoopConfig(), method="fabmap", fabmap=dataclasses.replace(LoopConfig().fabmap, min_p=t))
            det = LoopDetector(voc, det_cfg, idf=idf, training=feats[:TRAIN_FRAMES])
            found = [(r.loop.frame, r.loop.match) for r in map(det.process, feats) if r.loop]
            fab.append({"min_p": t, **score(found, len(refs), len(queries), gt)})
        out["fabmap_sweep"] = fab
        if args.pr_plot:
            pr_plot(sweep, fab, args.pr_plot)
    out["versions"] = versions()  # what the figures were measured with
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
