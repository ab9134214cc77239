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
- **per frame, features given** (what a SLAM system running its own ORB pays): ORB extraction of
  each frame on this thread, then ``LoopDetector.process`` of the extracted features, median and
  p95 ms, split into its stages (quantise, score, verify, add; the rest is the similarity,
  sequence and candidate stages), on the corridor's 222 frames and on a sequence of
  ``--long`` frames (default 10,000): the corridor driven again and again, each lap's frames
  shifted by a few pixels and brightened a little, so that no two laps give the same features.
  Twice: with a tree trained on the first 100 frames and their ``sample_idf``, and as the README
  writes it, ``LoopDetector(vocab)`` with no other argument on the tree ``vocabtree train
  corridor/ref --feature orb`` makes (the word weights it carries).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from record import record, stamped

from vocabtree import Vocabulary, runtime
from vocabtree.config import LOOKAHEAD, FeatureConfig, LoopConfig, default
from vocabtree.features import Features, decode, extract_gray, frames, list_images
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


def lap(gray: np.ndarray, k: int) -> np.ndarray:
    """Lap ``k`` of a frame: shifted by up to 3 pixels and brightened by up to 6 %."""
    if k == 0:
        return gray
    m = np.float32([[1, 0, k % 4 - 1.5], [0, 1, (k // 4) % 4 - 1.5]])
    moved = cv2.warpAffine(gray, m, (gray.shape[1], gray.shape[0]), borderMode=cv2.BORDER_REFLECT)
    return cv2.convertScaleAbs(moved, alpha=1 + 0.01 * (k % 7), beta=0)


def stage_timer(obj: object, name: str, into: dict[str, float]) -> None:
    """Wrap method ``name`` of ``obj`` so that its milliseconds add up in ``into[name]``."""
    fn = getattr(obj, name)

    def timed(*a, **k):
        t = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            into[name] = into.get(name, 0.0) + (time.perf_counter() - t) * 1e3

    setattr(obj, name, timed)


def per_frame(paths: list[str], n_frames: int, vocabulary: Vocabulary | None = None) -> dict:
    """ORB extraction and ``LoopDetector.process`` ms a frame over ``n_frames`` frames (the
    sequence ``paths`` lap after lap): with a tree trained on the first frames and their
    ``sample_idf``, or with ``vocabulary`` as ``LoopDetector(vocabulary)`` takes it, no other
    argument (the word weights it carries)."""
    cfg = FeatureConfig(kind="orb")
    grays = [decode(Path(p).read_bytes(), p) for p in paths]
    feats: list[Features] = []
    extract_ms = []
    for i in range(n_frames):  # as `vocabtree loops` extracts (LOOKAHEAD: its detector's start)
        k, j = divmod(i, len(grays))
        start = feats[i - LOOKAHEAD].threshold if i >= LOOKAHEAD else None
        t = time.perf_counter()
        feats.append(extract_gray(lap(grays[j], k), cfg, start=start))
        extract_ms.append((time.perf_counter() - t) * 1e3)
    if vocabulary is None:
        train = feats[:TRAIN_FRAMES]
        voc = Vocabulary.train([f.descriptors for f in train], feature=cfg, show_progress=False)
        det = LoopDetector(voc, idf=sample_idf(voc, train))
    else:
        det = LoopDetector(vocabulary)
    stages: dict[str, float] = {}
    stage_timer(det.vocabulary, "quantize", stages)
    for name in ("scores", "verify", "add_features"):
        stage_timer(det.db, name, stages)
    rows, loops = [], 0
    for f in feats:
        before = dict(stages)
        r = det.process(f)
        loops += r.loop is not None
        rows.append({"ms": r.ms, **{k: v - before.get(k, 0.0) for k, v in stages.items()}})
    ms = [r["ms"] for r in rows]
    ext = statistics.median(extract_ms)
    parts = {k: round(statistics.median(r.get(k, 0.0) for r in rows), 2)
             for k in ("quantize", "scores", "verify", "add_features")}
    last = rows[-len(rows) // 10:]  # how it grows: the last tenth of the sequence
    return {"frames": n_frames, "detector": "sample_idf" if vocabulary is None else "vocabulary",
            "loops": loops, "orb_extract_ms_median": round(ext, 2),
            "orb_extract_ms_p95": round(float(np.percentile(extract_ms, 95)), 2),
            "process_ms_median": round(statistics.median(ms), 2),
            "process_ms_p95": round(float(np.percentile(ms, 95)), 2),
            "process_ms_median_last_tenth": round(statistics.median(r["ms"] for r in last), 2),
            "median_over_extraction": round(statistics.median(ms) / ext, 3),
            "p95_over_extraction": round(float(np.percentile(ms, 95)) / ext, 3),
            "stages_ms_median": parts}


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


def loop_rows(out: dict) -> list[dict]:
    """The record's rows: each detector's loops on the corridor, and the per-frame timings."""
    systems = {"defaults": "vocabtree loops, sift", "orb": "vocabtree loops, orb",
               "fabmap_sift": "vocabtree loops --method fabmap, sift",
               "fabmap_orb": "vocabtree loops --method fabmap, orb"}
    rows = [stamped({"protocol": "corridor loops", "system": system, **out[key]})
            for key, system in systems.items() if key in out]
    for r in out["per_frame"]:
        figures = {k: v for k, v in r.items() if not isinstance(v, (dict, str))}
        system = (f"LoopDetector, ORB, {r['frames']} frames" if r["detector"] == "sample_idf" else
                  f"LoopDetector(vocab), ORB tree of vocabtree train, {r['frames']} frames")
        rows.append(stamped({"protocol": "loops per frame", "system": system, **figures}))
    return rows


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--json", action="store_true")
    p.add_argument("--pr-plot", metavar="OUT.png", help="precision-recall of both detectors' sweeps")
    p.add_argument("--long", type=int, default=10_000, help="frames of the long sequence (0: none)")
    p.add_argument("--per-frame-only", action="store_true", help="only the per-frame timings")
    p.add_argument("--record", action="store_true", help="write the rows into docs/benchmarks.json")
    args = p.parse_args()
    c = args.data / "corridor"
    refs, queries = list_images([c / "ref"]), list_images([c / "query"])
    gt = {int(k): set(v) for k, v in json.loads((c / "ground_truth.json").read_text()).items()}
    lengths = [n for n in (len(refs + queries), args.long) if n]
    out = {"per_frame": [per_frame(refs + queries, n) for n in lengths]}
    with tempfile.TemporaryDirectory() as tmp:  # the README's LoopDetector(vocab), vocab from the CLI
        subprocess.run([sys.executable, "-m", "vocabtree.cli", "--no-progress", "train", str(c / "ref"),
                        "--feature", "orb", "-o", f"{tmp}/orb.vtv"], check=True, capture_output=True)
        trained = Vocabulary.load(f"{tmp}/orb.vtv")
        out["per_frame"] += [per_frame(refs + queries, n, trained) for n in lengths]
    if args.per_frame_only:
        out["versions"] = versions()
        if args.record:
            record(loop_rows(out))
        print(json.dumps(out) if args.json else json.dumps(out, indent=2))
        return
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
    if args.record:
        record(loop_rows(out))
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
