"""``vocabtree loops``: loop closures in an image sequence, online."""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from ..config import FEATURE_KINDS, FeatureConfig, LoopConfig, TreeConfig, default
from ..errors import Error
from ..features import frames_for
from ..loops import detect
from ..viz import plot_loops
from ..vocab import Vocabulary
from .options import option, shown
from .render import json_line, warning


def register(sub) -> None:
    p = sub.add_parser("loops", help="detect loop closures in an image sequence (online)")
    p.add_argument("source", metavar="SOURCE",
                   help="directory of frames (sorted by name), @listfile, or video file")
    train_frames = default(LoopConfig, "train_frames")
    p.add_argument("--vocab", metavar="VOCAB",
                   help=f"vocabulary (default: trained on the first {train_frames} frames)")
    option(p, "--feature", FeatureConfig, "kind", "features when no --vocab is given", choices=FEATURE_KINDS)
    option(p, "--train-frames", LoopConfig, "train_frames", "frames that train the vocabulary (without "
           "--vocab) and fix the idf weights", metavar="N")
    option(p, "--every", LoopConfig, "every", "use every K-th frame", metavar="K")
    exclude = default(LoopConfig, "exclude_recent")
    p.add_argument("--exclude-recent", default=str(exclude), metavar="N|Ts",
                   help="latest frames never matched, in frames or (videos) seconds such as 4s "
                        f"(default {exclude} frames)")
    option(p, "--sequence", LoopConfig, "sequence", "frames of sequence evidence; 1 = single-frame "
           "decisions", metavar="L")
    option(p, "--velocities", LoopConfig, "velocities", "speed ratios of revisit to first visit searched",
           default=shown(default(LoopConfig, "velocities")), metavar="V,V,...")
    option(p, "--min-score", LoopConfig, "min_score", "least sequence score, in z units", metavar="S")
    option(p, "--min-ratio", LoopConfig, "min_ratio", "least normalised score with --sequence 1", metavar="R")
    option(p, "--consistency", LoopConfig, "consistency", "frames in a row whose matches must agree",
           metavar="K")
    p.add_argument("--min-inliers", type=int, default=default(LoopConfig, "verify").min_inliers, metavar="N",
                   help="inliers of the geometric check, either model "
                        f"(default {default(LoopConfig, 'verify').min_inliers})")
    option(p, "--seed", TreeConfig, "seed", "seed of the vocabulary trained without --vocab", metavar="S")
    p.add_argument("--json", action="store_true", help="one JSON line per loop, then a summary")
    p.add_argument("--plot", metavar="OUT.png", help="similarity matrix with loops (matplotlib)")
    p.set_defaults(run=run)


def _config(args: argparse.Namespace) -> LoopConfig:
    try:
        velocities = tuple(float(v) for v in args.velocities.split(","))
    except ValueError:
        raise Error(f"--velocities: not a comma-separated list of numbers: {args.velocities!r}") from None
    verify = dataclasses.replace(default(LoopConfig, "verify"), min_inliers=args.min_inliers,
                                 min_inliers_fundamental=args.min_inliers)
    return LoopConfig(exclude_recent=frames_for(args.exclude_recent, args.source, args.every),
                      sequence=args.sequence, velocities=velocities, min_score=args.min_score,
                      min_ratio=args.min_ratio, consistency=args.consistency,
                      train_frames=args.train_frames, every=args.every, verify=verify)


def run(args: argparse.Namespace) -> int:
    cfg = _config(args)
    voc = Vocabulary.load(args.vocab) if args.vocab else None
    names, results, loops = [], [], []
    t0 = time.perf_counter()
    for name, r in detect(args.source, voc, cfg, feature=args.feature,
                          keep_scores=bool(args.plot), tree=TreeConfig(seed=args.seed)):
        if r.frame < 0:
            warning(r.reason)
            continue
        names.append(name)
        results.append(r)
        if r.loop is None:
            continue
        lo = r.loop
        loops.append(lo)
        if args.json:
            json_line({"frame": lo.frame, "match": lo.match, "score": round(lo.score, 4),
                       "inliers": lo.verification.inliers, "path": name, "match_path": names[lo.match]})
        else:
            print(f"loop: frame {lo.frame} -> {lo.match}  score {lo.score:.2f}  "
                  f"{lo.verification.inliers} inliers ({lo.verification.model})  "
                  f"{name} -> {names[lo.match]}", flush=True)
    ms = [r.ms for r in results]
    summary = {"frames": len(results), "loops": len(loops),
               "ms_per_frame_median": round(float(np.median(ms)), 2) if ms else None,
               "seconds": round(time.perf_counter() - t0, 2)}
    if args.plot:
        plot_loops(results, args.plot)
    if args.json:
        json_line({"summary": summary})
    else:
        print(f"{summary['frames']} frames, {summary['loops']} loops, "
              f"{summary['ms_per_frame_median']} ms a frame (median, features included)")
    return 0
