"""``vocabtree loops``: loop closures in an image sequence, online."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from ..config import (
    LOOP_VERIFY,
    LOOP_VERIFY_BINARY,
    FabMapConfig,
    FeatureConfig,
    LoopConfig,
    TreeConfig,
    VerifyConfig,
    default,
)
from ..errors import FormatError, ParameterError, describe
from ..features import frames_for
from ..loops import FrameResult, detect
from ..viz import plot_loops
from ..vocab import Vocabulary
from .options import check_plot, option, shown
from .render import json_line, plural


def register(sub, common) -> None:
    p = sub.add_parser("loops", parents=[common], help="detect loop closures in an image sequence (online)")
    p.add_argument("source", metavar="SOURCE",
                   help="directory of frames (numbers in names by value), @listfile, or video file")
    train_frames = default(LoopConfig, "train_frames")
    p.add_argument("--vocab", metavar="VOCAB",
                   help=f"vocabulary (default: trained on the first {train_frames} frames)")
    option(p, "--feature", FeatureConfig, "kind", "features when no --vocab is given (a --vocab's are its "
           "own)", default=None, default_text=shown(default(FeatureConfig, "kind")))
    option(p, "--train-frames", LoopConfig, "train_frames", "frames that train the vocabulary (without "
           "--vocab) and fix the idf weights", metavar="N")
    option(p, "--every", LoopConfig, "every", "use every K-th frame", metavar="K")
    exclude = default(LoopConfig, "exclude_recent")
    p.add_argument("--exclude-recent", default=str(exclude), metavar="N|Ts", type=_window,
                   help="latest frames never matched, in frames or (videos) seconds such as 4s "
                        f"(default {exclude} frames)")
    option(p, "--sequence", LoopConfig, "sequence", "frames of sequence evidence; 1 = single-frame "
           "decisions", metavar="L")
    option(p, "--velocities", LoopConfig, "velocities", "speed ratios of revisit to first visit searched",
           default=default(LoopConfig, "velocities"), default_text=shown(default(LoopConfig, "velocities")),
           metavar="V,V,...", type=_velocities)
    option(p, "--min-score", LoopConfig, "min_score", "least sequence score, in z units", metavar="S")
    option(p, "--min-ratio", LoopConfig, "min_ratio", "least normalised score with --sequence 1", metavar="R")
    option(p, "--consistency", LoopConfig, "consistency", "frames in a row whose matches must agree",
           metavar="K")
    option(p, "--continuity", LoopConfig, "continuity", "frames after a loop during which a new loop must "
           "continue it (0: off)", metavar="N")
    option(p, "--embed-weight", LoopConfig, "embed_weight", "float descriptors: frames compared by "
           "(h + W s) / (1 + W) of their Hamming embedding similarity h and score s; 'none': by s alone",
           type=_weight, metavar="W")
    option(p, "--min-inliers", VerifyConfig, "min_inliers", "inliers of the geometric check, either model",
           default=None, default_text=f"{LOOP_VERIFY.min_inliers}; a fundamental matrix of binary features "
           f"{LOOP_VERIFY_BINARY.min_inliers_fundamental}", metavar="N")
    option(p, "--seed", TreeConfig, "seed", "seed of the vocabulary trained without --vocab", metavar="S",
           default=None, default_text=shown(default(TreeConfig, "seed")))
    option(p, "--method", LoopConfig, "method", "the detector: the sequence stages, or FAB-MAP's probability "
           "of a new place (docs/loops.md)")
    p.add_argument("--train-source", metavar="SOURCE",
                   help="frames that train the vocabulary, idf and FAB-MAP instead of SOURCE's first ones")
    option(p, "--min-p", FabMapConfig, "min_p", "with --method fabmap: least posterior of the matched "
           "place of a new loop", metavar="P")
    option(p, "--min-p-continued", FabMapConfig, "min_p_continued", "with --method fabmap: least posterior "
           "of a place that carries on the last loop (within --continuity frames)", metavar="P")
    option(p, "--new-place", FabMapConfig, "new_place", "with --method fabmap: how p(Z | new place) is "
           "estimated")
    p.add_argument("--json", action="store_true", help="one JSON line per loop, then a summary")
    p.add_argument("--all-frames", action="store_true",
                   help="with --json, also one line per frame without a loop ({frame, reason})")
    p.add_argument("--gt", metavar="FILE.json",
                   help='true loops, JSON {"frame": [earlier frames of the same place], ...} (frames '
                        "as 0-based positions in SOURCE): prints precision and recall, draws them in --plot")
    p.add_argument("--plot", metavar="OUT.png", help="similarity matrix with loops (matplotlib)")
    p.set_defaults(run=run)


def _weight(text: str) -> float | None:
    """``--embed-weight``: a number, or none."""
    if text.lower() == "none":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number nor 'none': {text!r}") from None


def _velocities(text: str) -> tuple[float, ...]:
    """``--velocities``: positive numbers, comma-separated."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {text!r}") from None
    if not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"each speed ratio must be a positive number (got {text})")
    return values


def _window(text: str) -> str:
    """``--exclude-recent``: frames (``40``) or seconds (``4s``), its form checked as it is parsed."""
    number = text.strip().lower().removesuffix("s")
    try:
        ok = (float(number) if text.strip().lower().endswith("s") else int(number)) >= 0
    except ValueError:
        ok = False
    if not ok:
        raise argparse.ArgumentTypeError(f"not a number of frames (40) or seconds (4s): {text!r}")
    return text


def _config(args: argparse.Namespace) -> LoopConfig:
    velocities = args.velocities
    verify = None if args.min_inliers is None else dataclasses.replace(
        LOOP_VERIFY, min_inliers=args.min_inliers, min_inliers_fundamental=args.min_inliers)
    return LoopConfig(exclude_recent=frames_for(args.exclude_recent, args.source, args.every),
                      sequence=args.sequence, velocities=velocities, min_score=args.min_score,
                      min_ratio=args.min_ratio, consistency=args.consistency, continuity=args.continuity,
                      train_frames=args.train_frames, every=args.every, verify=verify,
                      method=args.method, embed_weight=args.embed_weight,
                      fabmap=FabMapConfig(min_p=args.min_p, min_p_continued=args.min_p_continued,
                                          new_place=args.new_place))


def read_truth(path: str) -> dict[int, set[int]]:
    """Ground-truth loops: frame -> the earlier frames that show the same place."""
    try:
        raw = json.loads(Path(path).read_text())
        return {int(k): {int(j) for j in v} for k, v in raw.items()}
    except (OSError, ValueError, TypeError, AttributeError) as e:
        raise FormatError(describe(path, f"cannot read loop ground truth ({e})")) from None


def accuracy(loops: list, truth: dict[int, set[int]]) -> dict:
    """Precision of the accepted loops and recall over the frames that have a true loop."""
    correct = {lo.frame for lo in loops if lo.match in truth.get(lo.frame, ())}
    wanted = {f for f, js in truth.items() if js}
    return {"precision": round(sum(lo.match in truth.get(lo.frame, ()) for lo in loops) / len(loops), 4)
            if loops else None,
            "recall": round(len(correct & wanted) / len(wanted), 4) if wanted else None,
            "true_loop_frames": len(wanted)}


def _loop_line(args, r: FrameResult, name: str, names: dict, times: dict) -> None:
    lo = r.loop
    if lo is None:
        return
    if args.json:
        row = {"frame": lo.frame, "match": lo.match, "score": round(lo.score, 4),
               "inliers": lo.verification.inliers, "path": name, "match_path": names[lo.match],
               **_probabilities(r)}
        if r.time_s is not None:
            row.update(time_s=r.time_s, match_time_s=times.get(lo.match))
        json_line(row)
    else:
        print(f"loop: frame {lo.frame} -> {lo.match}  score {lo.score:.2f}  "
              f"{lo.verification.inliers} inliers ({lo.verification.model})  "
              f"{name} -> {names[lo.match]}", flush=True)


def _probabilities(r: FrameResult) -> dict:
    """FAB-MAP's ``p_new`` and ``p_match`` of a frame (nothing for the default detector)."""
    out = {}
    if r.p_new is not None:
        out["p_new"] = round(r.p_new, 6)
    if r.p_match is not None:
        out["p_match"] = round(r.p_match, 6)
    return out


def run(args: argparse.Namespace) -> int:
    if args.plot:
        check_plot(args.plot)
    truth = read_truth(args.gt) if args.gt else None
    cfg = _config(args)
    voc = Vocabulary.load(args.vocab) if args.vocab else None
    if voc is not None and args.feature is not None and args.feature != voc.feature.kind:
        raise ParameterError(f"--feature {args.feature}, but {args.vocab} is a vocabulary of "
                             f"{voc.feature.kind} features: leave --feature out with --vocab")
    if voc is not None and args.seed is not None:
        raise ParameterError("--seed seeds the vocabulary trained without --vocab: leave it out with --vocab")
    names, times, results, loops, skipped = {}, {}, [], [], 0
    t0 = time.perf_counter()
    feature = FeatureConfig() if args.feature is None else FeatureConfig(kind=args.feature)
    tree = TreeConfig() if args.seed is None else TreeConfig(seed=args.seed)
    for name, r in detect(args.source, voc, cfg, feature=feature, keep_scores=bool(args.plot), tree=tree,
                          train_source=args.train_source):
        names[r.frame], times[r.frame] = name, r.time_s
        if r.skipped:
            skipped += 1
            args.out.warning(f"frame {r.frame} {r.reason}")
            continue
        results.append(r)
        if r.loop is not None:
            loops.append(r.loop)
            _loop_line(args, r, name, names, times)
        elif args.json and args.all_frames:
            json_line({"frame": r.frame, "reason": r.reason, "path": name,
                       **({"p_new": round(r.p_new, 6)} if r.p_new is not None else {})})
    ms = [r.ms for r in results]
    summary = {"frames": len(results) + skipped, "loops": len(loops), "skipped": skipped,
               "ms_per_frame_median": round(float(np.median(ms)), 2) if ms else None,
               "seconds": round(time.perf_counter() - t0, 2)}
    if truth is not None:
        summary.update(accuracy(loops, truth))
    if args.plot:
        plot_loops(results, args.plot, truth, "FAB-MAP posterior p(place | frame)"
                   if cfg.method == "fabmap" else "bag-of-words score")
    if args.json:
        json_line({"summary": summary})
    else:
        print(f"{summary['frames']} frames ({skipped} skipped), {plural(len(loops), 'loop')}, "
              f"{summary['ms_per_frame_median']} ms a frame (median, features included)")
        if truth is not None:
            print(f"against {args.gt}: precision {summary['precision']}, recall {summary['recall']} "
                  f"({summary['true_loop_frames']} frames with a true loop)")
    if args.plot:
        args.out.wrote(args.plot, "similarity matrix")
    return 0
