"""``vocabtree evaluate LAYOUT``: retrieval scored on a standard dataset layout."""

from __future__ import annotations

import argparse
import json
from contextlib import ExitStack

from .. import eval as ev
from ..config import (
    AddConfig,
    FeatureConfig,
    IndexConfig,
    QueryConfig,
    SequenceConfig,
    TreeConfig,
    default,
)
from ..viz import plot_evaluation
from ..vocab import Vocabulary
from .options import (
    check_plot,
    dask_option,
    embed_config,
    embed_options,
    feature_options,
    option,
    patience_option,
    sequence_config,
    tree_options,
    views_option,
    whole_option,
)

#: Figures printed, in order, when present.
KEYS = ("ns_score", "map", "recall@1", "recall@5", "recall@10", "pr_auc", "recall@100%precision",
        "train_s", "add_ms", "feat_ms", "query_ms")


def register(sub, common) -> None:
    e = sub.add_parser("evaluate", parents=[common], help="score retrieval on a standard dataset layout")
    esub = e.add_subparsers(dest="layout", required=True, metavar="LAYOUT", help="the dataset's layout")
    shared = argparse.ArgumentParser(add_help=False)
    _shared_options(shared)
    layouts = [shared, common]
    eu = esub.add_parser("ukbench", parents=layouts, help="UKBench: N-S score, mAP, recall@1")
    eu.add_argument("root", metavar="ROOT", help="folder of ukbenchNNNNN.jpg images")
    eu.add_argument("--distractors", action="append", default=[], metavar="DIR",
                    help="images added to the database only (repeatable)")
    eg_ = esub.add_parser("groups", parents=layouts,
                          help="images in groups (e.g. the shared landmarks set): mAP, recall@1")
    eg_.add_argument("root", metavar="ROOT", help="folder of the grouped images")
    eg_.add_argument("--gt", required=True, metavar="FILE.json",
                     help='JSON {"file name": "group", ...}; each named image queries, its group mates '
                          "are relevant")
    eg_.add_argument("--distractors", action="append", default=[], metavar="DIR",
                     help="images added to the database only (repeatable)")
    eh = esub.add_parser("holidays", parents=layouts, help="INRIA Holidays: mAP")
    eh.add_argument("root", metavar="ROOT", help="folder of NNNNNN.jpg images")
    eo = esub.add_parser("oxford", parents=layouts, help="Oxford5k / Paris6k: mAP")
    eo.add_argument("root", metavar="ROOT", help="folder of the images")
    eo.add_argument("--gt", required=True, metavar="GTDIR", help="folder of NAME_query/good/ok/junk.txt")
    ev_ = esub.add_parser("vpr", parents=layouts,
                          help="two traversals: recall@1/5/10, PR AUC, recall at 100%% precision")
    ev_.add_argument("--ref", required=True, metavar="DIR", help="reference traversal (the database)")
    ev_.add_argument("--query", required=True, metavar="DIR", help="query traversal")
    ev_.add_argument("--gt", required=True, metavar="FILE.json",
                     help='JSON {"query stem": [matching ref stems, ...]} (integer file stems)')
    option(ev_, "--sequence", SequenceConfig, "length", "also answer the queries in order as a sequence of "
           "the latest N frames against the reference traversal (docs/sequences.md)", default=None,
           default_text="off", metavar="N")
    ev_.add_argument("--reverse", action="store_true", help="drive the query traversal backwards")
    ev_.add_argument("--every", type=int, default=1, metavar="K",
                     help="use every K-th query frame (default 1: all)")
    eg = esub.add_parser("homography", parents=layouts,
                         help="Oxford-affine / HPatches sequence: rank of each image for img1")
    eg.add_argument("seq", metavar="SEQDIR", help="folder of img1..imgN and H1toNp (or 1..N.ppm, H_1_N)")
    e.set_defaults(run=run)


def _shared_options(common: argparse.ArgumentParser) -> None:
    feature_options(common)
    tree_options(common)
    option(common, "--sample", TreeConfig, "sample", "descriptors kept for training, sampled uniformly",
           metavar="N")
    option(common, "--max-iter", TreeConfig, "max_iter", "cap on Lloyd iterations per node", metavar="N")
    option(common, "--centres", TreeConfig, "centres", "how float centres are stored (see train)")
    option(common, "--weighting", IndexConfig, "weighting", "word weighting of the database")
    option(common, "--batch-size", AddConfig, "batch_size", "images per atomic commit", metavar="N")
    option(common, "--top", QueryConfig, "top", "results listed per query in --json output (metrics use "
           "full rankings)", metavar="K")
    option(common, "--score", IndexConfig, "score", "score of the database")
    option(common, "--score-levels", IndexConfig, "score_levels", "tree levels scored, deepest first",
           metavar="N")
    option(common, "--beam", IndexConfig, "beam", "tree descent beam width", metavar="W")
    verify = default(QueryConfig, "verify")
    common.add_argument("--verify", action=argparse.BooleanOptionalAction, default=verify,
                        help="verify the top candidates geometrically and re-rank, as query does "
                             f"(default {verify})")
    option(common, "--verify-top", QueryConfig, "verify_top", "candidates verified", metavar="N")
    patience_option(common)
    option(common, "--expand", QueryConfig, "expand", "average query expansion over the best N verified "
           "results (see query)", metavar="N")
    embed_options(common)
    views_option(common)
    whole_option(common)
    common.add_argument("--workdir", metavar="DIR",
                        help="keep the vocabulary and database here (default: a temporary directory)")
    common.add_argument("--json", action="store_true", help="print one JSON object")
    common.add_argument("--plot", metavar="OUT.png",
                        help="plot: PR curve (vpr), rank and corner error per image (homography), "
                             "per-query AP (others); matplotlib")
    option(common, "--shards", AddConfig, "shards", "index the database images in K shards",
           default_text="one plain database", metavar="K")
    dask_option(common, "extract the sample and the database images, and answer the queries,")
    common.add_argument("--vocab", metavar="VOCAB",
                        help="use this vocabulary instead of training one on the database images "
                             "(--feature, --max-features and the tree options then come from it)")


def _protocol(args: argparse.Namespace) -> ev.Benchmark:
    if args.layout == "ukbench":
        return ev.ukbench(args.root, args.distractors)
    if args.layout == "groups":
        return ev.groups(args.root, args.gt, args.distractors)
    if args.layout == "holidays":
        return ev.holidays(args.root)
    if args.layout == "oxford":
        return ev.oxford(args.root, args.gt)
    if args.layout == "vpr":
        return ev.traversed(ev.vpr(args.ref, args.query, args.gt), args.reverse, args.every)
    return ev.homography(args.seq)


def run(args: argparse.Namespace) -> int:
    if args.plot:
        check_plot(args.plot)
    vocabulary = Vocabulary.load(args.vocab) if args.vocab else None
    protocol = _protocol(args)
    settings = ev.Settings(
        feature=vocabulary.feature if vocabulary else FeatureConfig(kind=args.feature,
                                                                     max_features=args.max_features,
                                                                     first_octave=args.first_octave),
        tree=TreeConfig(branching=vocabulary.branching, depth=vocabulary.depth,
                        seed=vocabulary.meta.get("seed", args.seed)) if vocabulary else
        TreeConfig(branching=args.branching, depth=args.depth, seed=args.seed, sample=args.sample,
                   max_iter=args.max_iter, centres=args.centres),
        index=IndexConfig(weighting=args.weighting, score=args.score, score_levels=args.score_levels,
                          beam=args.beam, whole=args.whole != "off"),
        add=AddConfig(batch_size=args.batch_size),
        sequence=sequence_config(args.sequence, args.whole) if getattr(args, "sequence", None) else None,
        query=QueryConfig(top=args.top, verify=args.verify, verify_top=args.verify_top,
                          patience=args.patience, expand=args.expand,
                          affine_views=args.affine_views, **embed_config(args)))
    with ExitStack() as stack:
        cluster = None
        if args.dask:
            from ..distributed import DaskWork, connect

            cluster = DaskWork(stack.enter_context(connect(args.dask)))
        result = ev.run(protocol, settings, args.workdir, show_progress=args.progress, vocabulary=vocabulary,
                        shards=args.shards, cluster=cluster)
    if args.plot:
        plot_evaluation(result, args.plot)
        args.out.wrote(args.plot, "evaluation plot")
    for reason in result["skipped"]:
        args.out.warning(f"skipped: {reason}")
    if args.json:
        print(json.dumps(result))
        return 0
    s = result["settings"]
    print(f"{result['protocol']}: {result['database_images']} database images, "
          f"{result['queries']} queries; {s['feature']}, branching {s['branching']}, "
          f"depth {s['depth']}, {s['words']} words")
    for k in KEYS:
        if result.get(k) is not None:
            v = result[k]
            print(f"  {k:22s} {v:.4f}" if isinstance(v, float) else f"  {k:22s} {v}")
    if "sequence" in result:
        seq = result["sequence"]
        print(f"  sequence of {seq['length']} frames:")
        for k in ("recall@1", "pr_auc", "recall@100%precision"):
            print(f"    {k:20s} {seq[k]:.4f}")
    for name, rank in result.get("ranks", {}).items():
        print(f"  rank of {name:14s} {rank}")
    for name, err in result.get("corner_error", {}).items():
        print(f"  corner error {name:10s} {'not verified' if err is None else f'{err:.2f} px'}")
    return 0
