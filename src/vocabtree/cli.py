"""The ``vocabtree`` command: train, add, query, show, loops, remove, info, evaluate, demo."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time

import numpy as np

from . import __version__
from .database import DEFAULT_BEAM, DEFAULT_SCORE_LEVELS, DEFAULT_VERIFY_TOP, Database
from .errors import Error, ImageError
from .features import FEATURE_KINDS, FeatureConfig, extract, list_images
from .loops import LOOP_VERIFY, TRAIN_FRAMES, LoopConfig
from .scoring import SCORES, WEIGHTINGS
from .store import is_database
from .verify import VerifyConfig
from .vocabulary import DEFAULT_DEPTH, Vocabulary, vocabulary_info

log = logging.getLogger("vocabtree")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vocabtree",
        description="Image retrieval and place recognition with a vocabulary tree.",
        epilog="IMAGES are files, directories (searched recursively for image files) or @listfiles "
               "(one path per line).",
    )
    p.add_argument("--version", action="version", version=f"vocabtree {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="show progress bars (default: when stderr is a terminal)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    t = sub.add_parser("train", help="train a vocabulary tree from images")
    t.add_argument("images", nargs="+", metavar="IMAGES")
    t.add_argument("-o", "--output", required=True, metavar="VOCAB", help="vocabulary file to write")
    t.add_argument("--feature", choices=FEATURE_KINDS, default="sift")
    t.add_argument("--branching", type=int, default=10, metavar="B")
    t.add_argument("--depth", type=int, default=DEFAULT_DEPTH, metavar="L",
                   help=f"tree depth (default {DEFAULT_DEPTH}; nodes of one descriptor stay leaves)")
    t.add_argument("--max-features", type=int, default=1000, metavar="N",
                   help="features per image (default 1000)")
    t.add_argument("--sample", type=int, default=1_000_000, metavar="N",
                   help="descriptors kept for training, sampled uniformly (default 1000000)")
    t.add_argument("--max-iter", type=int, default=25, metavar="N",
                   help="cap on Lloyd iterations per node (default 25)")
    t.add_argument("--seed", type=int, default=0, metavar="S")

    a = sub.add_parser("add", help="add images to a database (created when missing)")
    a.add_argument("db", metavar="DB")
    a.add_argument("images", nargs="+", metavar="IMAGES")
    a.add_argument("--vocab", metavar="VOCAB", help="vocabulary file (required to create DB)")
    a.add_argument("--weighting", choices=WEIGHTINGS, default="tf-idf",
                   help="word weighting of a new database (default tf-idf)")
    a.add_argument("--score", choices=tuple(SCORES), default="l1",
                   help="default score of a new database (default l1)")
    a.add_argument("--score-levels", type=int, default=DEFAULT_SCORE_LEVELS, metavar="N",
                   help="tree levels scored in a new database, deepest first "
                        f"(default {DEFAULT_SCORE_LEVELS})")
    a.add_argument("--beam", type=int, default=DEFAULT_BEAM, metavar="W",
                   help=f"beam width of the tree descent in a new database (default {DEFAULT_BEAM}; "
                        "1: greedy)")
    a.add_argument("--batch-size", type=int, default=256, metavar="N",
                   help="images per atomic commit (default 256)")

    q = sub.add_parser("query", help="find the database images most similar to each query")
    q.add_argument("db", metavar="DB")
    q.add_argument("images", nargs="+", metavar="IMAGES")
    q.add_argument("--top", type=int, default=10, metavar="K")
    q.add_argument("--json", action="store_true", help="one JSON object per query and line")
    q.add_argument("--score", choices=tuple(SCORES), default=None,
                   help="score (default: the database's)")
    q.add_argument("--stop-words", type=int, default=0, metavar="N",
                   help="ignore the N most frequent words (faster, approximate)")
    _verify_options(q)

    s = sub.add_parser("show", help="draw a query beside its top results with inlier matches")
    s.add_argument("db", metavar="DB")
    s.add_argument("query", metavar="QUERY")
    s.add_argument("--top", type=int, default=5, metavar="K", help="results drawn (default 5)")
    s.add_argument("-o", "--output", required=True, metavar="OUT.png")
    s.add_argument("--verify-top", type=int, default=DEFAULT_VERIFY_TOP, metavar="N",
                   help=f"candidates verified (default {DEFAULT_VERIFY_TOP})")

    lp = sub.add_parser("loops", help="detect loop closures in an image sequence (online)")
    lp.add_argument("source", metavar="SOURCE",
                    help="directory of frames (sorted by name), @listfile, or video file")
    lp.add_argument("--vocab", metavar="VOCAB",
                    help=f"vocabulary (default: trained on the first {TRAIN_FRAMES} frames)")
    lp.add_argument("--feature", choices=FEATURE_KINDS, default="sift",
                    help="features when no --vocab is given (default sift)")
    lp.add_argument("--train-frames", type=int, default=TRAIN_FRAMES, metavar="N")
    lp.add_argument("--every", type=int, default=1, metavar="K", help="use every K-th frame")
    d = LoopConfig()
    lp.add_argument("--exclude-recent", default=str(d.exclude_recent), metavar="N|Ts",
                    help=f"latest frames never matched, in frames or (videos) seconds such as 4s "
                         f"(default {d.exclude_recent} frames)")
    lp.add_argument("--sequence", type=int, default=d.sequence, metavar="L",
                    help=f"frames of sequence evidence; 1 = single-frame decisions (default {d.sequence})")
    lp.add_argument("--velocities", default=",".join(map(str, d.velocities)), metavar="V,V,...",
                    help="speed ratios of revisit to first visit searched (default 1.0)")
    lp.add_argument("--min-score", type=float, default=d.min_score, metavar="S",
                    help=f"least sequence score, in z units (default {d.min_score})")
    lp.add_argument("--min-ratio", type=float, default=d.min_ratio, metavar="R",
                    help=f"least normalised score with --sequence 1 (default {d.min_ratio})")
    lp.add_argument("--consistency", type=int, default=d.consistency, metavar="K",
                    help=f"frames in a row whose matches must agree (default {d.consistency})")
    lp.add_argument("--min-inliers", type=int, default=d.verify.min_inliers, metavar="N",
                    help=f"inliers of the geometric check (default {d.verify.min_inliers})")
    lp.add_argument("--seed", type=int, default=0, metavar="S")
    lp.add_argument("--json", action="store_true", help="one JSON line per loop, then a summary")
    lp.add_argument("--plot", metavar="OUT.png", help="similarity matrix with loops (matplotlib)")

    r = sub.add_parser("remove", help="remove images from a database by id")
    r.add_argument("db", metavar="DB")
    r.add_argument("ids", nargs="+", type=int, metavar="ID")

    i = sub.add_parser("info", help="print a database's (or vocabulary's) figures as JSON")
    i.add_argument("db", metavar="DB")

    e = sub.add_parser("evaluate", help="score retrieval on a standard dataset layout")
    esub = e.add_subparsers(dest="layout", required=True, metavar="LAYOUT")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--feature", choices=FEATURE_KINDS, default="sift")
    common.add_argument("--max-features", type=int, default=1000, metavar="N")
    common.add_argument("--branching", type=int, default=10, metavar="B")
    common.add_argument("--depth", type=int, default=DEFAULT_DEPTH, metavar="L")
    common.add_argument("--seed", type=int, default=0, metavar="S")
    common.add_argument("--top", type=int, default=10, metavar="K",
                        help="results listed per query in --json output (metrics use full rankings)")
    common.add_argument("--score", choices=tuple(SCORES), default="l1")
    common.add_argument("--score-levels", type=int, default=DEFAULT_SCORE_LEVELS, metavar="N")
    common.add_argument("--beam", type=int, default=DEFAULT_BEAM, metavar="W",
                        help="tree descent beam width")
    common.add_argument("--verify", action="store_true",
                        help="verify the top candidates geometrically and re-rank (see query)")
    common.add_argument("--verify-top", type=int, default=DEFAULT_VERIFY_TOP, metavar="N")
    common.add_argument("--workdir", metavar="DIR",
                        help="keep the vocabulary and database here (default: a temporary directory)")
    common.add_argument("--json", action="store_true", help="print one JSON object")
    common.add_argument("--plot", metavar="OUT.png", help="plot PR curve / per-query AP (matplotlib)")
    eu = esub.add_parser("ukbench", parents=[common], help="UKBench: N-S score, mAP, recall@1")
    eu.add_argument("root", metavar="ROOT")
    eu.add_argument("--distractors", action="append", default=[], metavar="DIR")
    eh = esub.add_parser("holidays", parents=[common], help="INRIA Holidays: mAP")
    eh.add_argument("root", metavar="ROOT")
    eo = esub.add_parser("oxford", parents=[common], help="Oxford5k / Paris6k: mAP")
    eo.add_argument("root", metavar="ROOT")
    eo.add_argument("--gt", required=True, metavar="GTDIR")
    ev = esub.add_parser("vpr", parents=[common],
                         help="two traversals: recall@1/5/10, PR AUC, recall at 100%% precision")
    ev.add_argument("--ref", required=True, metavar="DIR")
    ev.add_argument("--query", required=True, metavar="DIR")
    ev.add_argument("--gt", required=True, metavar="FILE.json")
    eg = esub.add_parser("homography", parents=[common],
                         help="Oxford-affine / HPatches sequence: rank of each image for img1")
    eg.add_argument("seq", metavar="SEQDIR")

    d = sub.add_parser("demo", help="build, query and score a database of bundled photos")
    d.add_argument("--json", action="store_true", help="print the summary as JSON")
    d.add_argument("--feature", choices=FEATURE_KINDS, default="sift")
    d.add_argument("--seed", type=int, default=0, metavar="S")
    d.add_argument("--keep", metavar="DIR", help="keep the demo's images and database in DIR")
    return p


def _verify_options(p: argparse.ArgumentParser) -> None:
    d = VerifyConfig()
    p.add_argument("--verify", action="store_true",
                   help="verify the top candidates geometrically (homography or fundamental "
                        "matrix) and re-rank: verified first, by inliers")
    p.add_argument("--verify-top", type=int, default=DEFAULT_VERIFY_TOP, metavar="N",
                   help=f"candidates verified (default {DEFAULT_VERIFY_TOP})")
    p.add_argument("--min-inliers", type=int, default=d.min_inliers, metavar="N",
                   help=f"inliers of a verified homography (default {d.min_inliers})")
    p.add_argument("--min-inliers-fundamental", type=int, default=d.min_inliers_fundamental,
                   metavar="N", help="inliers of a verified fundamental matrix "
                                     f"(default {d.min_inliers_fundamental})")


def _hit_json(h, verify: bool) -> dict:
    """A result as JSON; with verification also ``inliers``, ``verified`` and ``model`` (whose
    matrix maps query pixels to the result's; null when no model was fitted or tried)."""
    out = {"id": h.id, "path": h.path, "score": h.score}
    if verify:
        v = h.verification
        out.update({"inliers": 0 if v is None else v.inliers,
                    "verified": v is not None and v.verified,
                    "model": None if v is None or v.model is None else
                    {"type": v.model, "matrix": np.asarray(v.matrix).tolist()}})
    return out


def _cmd_train(args) -> int:
    paths = list_images(args.images)
    if not paths:
        raise Error("train: no images given")
    t0 = time.perf_counter()
    voc = Vocabulary.train(
        paths,
        feature=FeatureConfig(kind=args.feature, max_features=args.max_features),
        branching=args.branching, depth=args.depth, sample=args.sample,
        max_iter=args.max_iter, seed=args.seed, show_progress=args.progress,
    )
    size = voc.save(args.output)
    m = voc.meta
    print(f"{args.output}: {voc.n_words} words (branching {voc.branching}, depth {voc.depth}, "
          f"{voc.feature.kind}) from {m['n_train_descriptors']} descriptors of "
          f"{m['n_train_items']} images, {size / 1e6:.1f} MB, {time.perf_counter() - t0:.1f} s")
    return 0


def _cmd_add(args) -> int:
    paths = list_images(args.images)
    if is_database(args.db):
        db = Database.open(args.db, writable=True)
    else:
        if not args.vocab:
            raise Error(f"{args.db}: no such database; give --vocab VOCAB to create it")
        db = Database.create(args.db, args.vocab, weighting=args.weighting, score=args.score,
                             score_levels=args.score_levels, beam=args.beam)
    t0 = time.perf_counter()
    with db:
        rep = db.add(paths, batch_size=args.batch_size, show_progress=args.progress)
        total = len(db)
    dt = time.perf_counter() - t0
    print(f"{args.db}: added {len(rep.ids)} images in {dt:.1f} s "
          f"({len(rep.duplicates)} already indexed, {len(rep.skipped)} skipped); {total} in all")
    for _name, reason in rep.skipped:
        print(f"skipped: {reason}", file=sys.stderr)
    return 1 if rep.skipped else 0


def _cmd_query(args) -> int:
    paths = list_images(args.images)
    status = 0
    cfg = VerifyConfig(min_inliers=args.min_inliers,
                       min_inliers_fundamental=args.min_inliers_fundamental)
    with Database.open(args.db) as db:
        for path in paths:
            try:
                hits = db.query(path, top=args.top, score=args.score, stop_words=args.stop_words,
                                verify=args.verify, verify_top=args.verify_top, verify_config=cfg)
            except ImageError as e:
                print(f"vocabtree: error: {e}", file=sys.stderr)
                status = 1
                continue
            if args.json:
                results = [_hit_json(h, args.verify) for h in hits]
                print(json.dumps({"query": path, "results": results}), flush=True)
            else:
                print(path)
                for rank, h in enumerate(hits, 1):
                    v = h.verification
                    mark = "" if not args.verify else (
                        "  (not verified)" if v is None else
                        f"  {'verified' if v.verified else 'rejected'}: {v.inliers} inliers, "
                        f"{v.model or 'no model'}")
                    print(f"  {rank:3d}  {h.score:8.4f}  {h.id:7d}  {h.path}{mark}")
    return status


def _cmd_remove(args) -> int:
    with Database.open(args.db, writable=True) as db:
        db.remove(args.ids)
        print(f"{args.db}: removed {len(set(args.ids))} images; {len(db)} left")
    return 0


def _cmd_info(args) -> int:
    if os.path.isfile(args.db):
        info = vocabulary_info(Vocabulary.load(args.db), args.db)
    else:
        with Database.open(args.db) as db:
            info = db.info()
    print(json.dumps(info, indent=2))
    return 0


def _cmd_evaluate(args) -> int:
    from . import evaluate as ev

    layouts = {
        "ukbench": lambda: ev.ukbench(args.root, args.distractors),
        "holidays": lambda: ev.holidays(args.root),
        "oxford": lambda: ev.oxford(args.root, args.gt),
        "vpr": lambda: ev.vpr(args.ref, args.query, args.gt),
        "homography": lambda: ev.homography(args.seq),
    }
    protocol = layouts[args.layout]()
    settings = ev.Settings(feature=args.feature, max_features=args.max_features,
                           branching=args.branching, depth=args.depth, seed=args.seed, top=args.top,
                           score=args.score, score_levels=args.score_levels, beam=args.beam,
                           verify=args.verify, verify_top=args.verify_top)
    result = ev.run(protocol, settings, args.workdir, show_progress=args.progress)
    if args.plot:
        ev.plot(result, args.plot)
    if args.json:
        print(json.dumps(result))
        return 0
    keys = ["ns_score", "map", "recall@1", "recall@5", "recall@10", "pr_auc",
            "recall@100%precision", "train_s", "add_ms", "feat_ms", "query_ms"]
    print(f"{result['protocol']}: {result['database_images']} database images, "
          f"{result['queries']} queries; {settings.feature}, branching {settings.branching}, "
          f"depth {result['settings']['depth']}, {result['settings']['words']} words")
    for k in keys:
        if result.get(k) is not None:
            v = result[k]
            print(f"  {k:22s} {v:.4f}" if isinstance(v, float) else f"  {k:22s} {v}")
    for name, rank in result.get("ranks", {}).items():
        print(f"  rank of {name:14s} {rank}")
    for name, err in result.get("corner_error", {}).items():
        shown = "not verified" if err is None else f"{err:.2f} px"
        print(f"  corner error {name:10s} {shown}")
    for reason in result["skipped"]:
        print(f"skipped: {reason}", file=sys.stderr)
    return 0


def _cmd_show(args) -> int:
    from .show import draw

    with Database.open(args.db) as db:
        feats = extract(args.query, db.vocabulary.feature)
        hits = db.query(feats, top=args.top, verify=True, verify_top=max(args.verify_top, args.top))
        draw(args.query, hits, args.output, feats.xy, [db.keypoints(h.id)["xy"] for h in hits])
    print(f"{args.output}: {args.query} and its top {len(hits)} results")
    return 0


def _cmd_loops(args) -> int:
    from .loops import detect, frames_for, plot_loops

    try:
        velocities = tuple(float(v) for v in args.velocities.split(","))
    except ValueError:
        raise Error(f"--velocities: not a comma-separated list of numbers: {args.velocities!r}") from None
    verify = dataclasses.replace(LOOP_VERIFY, min_inliers=args.min_inliers,
                                 min_inliers_fundamental=args.min_inliers)
    cfg = LoopConfig(exclude_recent=frames_for(args.exclude_recent, args.source, args.every),
                     sequence=args.sequence,
                     velocities=velocities, min_score=args.min_score, min_ratio=args.min_ratio,
                     consistency=args.consistency, verify=verify)
    voc = Vocabulary.load(args.vocab) if args.vocab else None
    names, results, loops = [], [], []
    t0 = time.perf_counter()
    for name, r in detect(args.source, voc, cfg, feature=args.feature, every=args.every,
                          train_frames=args.train_frames, keep_scores=bool(args.plot),
                          seed=args.seed):
        if r.frame < 0:
            print(f"vocabtree: warning: {r.reason}", file=sys.stderr)
            continue
        names.append(name)
        results.append(r)
        if r.loop is None:
            continue
        lo = r.loop
        loops.append(lo)
        if args.json:
            print(json.dumps({"frame": lo.frame, "match": lo.match, "score": round(lo.score, 4),
                              "inliers": lo.verification.inliers, "path": name,
                              "match_path": names[lo.match]}), flush=True)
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
        print(json.dumps({"summary": summary}))
    else:
        print(f"{summary['frames']} frames, {summary['loops']} loops, "
              f"{summary['ms_per_frame_median']} ms a frame (median, features included)")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(feature=args.feature, seed=args.seed, as_json=args.json, keep=args.keep,
                    show_progress=args.progress)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``vocabtree`` console script; returns the exit status."""
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="vocabtree: %(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    handler = globals()[f"_cmd_{args.command}"]
    try:
        return handler(args)
    except Error as e:
        print(f"vocabtree: error: {e}", file=sys.stderr)
    except OSError as e:
        where = e.filename if e.filename is not None else args.command
        print(f"vocabtree: error: {where}: {e.strerror or e}", file=sys.stderr)
    except KeyboardInterrupt:
        print("vocabtree: interrupted", file=sys.stderr)
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
