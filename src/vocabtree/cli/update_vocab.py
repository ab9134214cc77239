"""``vocabtree update-vocab``: retrain a database's vocabulary on its own features and re-index."""

from __future__ import annotations

import argparse

from ..config import AddConfig, TreeConfig
from ..layouts import open_database
from .options import dask_option, option
from .render import plural


def register(sub, common) -> None:
    p = sub.add_parser("update-vocab", parents=[common],
                       help="retrain a database's vocabulary on its descriptors and re-index (stored "
                            "ones; a compact database's images are read again; queries go on meanwhile)")
    p.add_argument("db", metavar="DB", help="database directory")
    option(p, "--sample", TreeConfig, "sample", "stored descriptors kept for training, sampled "
           "uniformly", metavar="N")
    option(p, "--seed", TreeConfig, "seed", "random seed of the k-means", metavar="S")
    option(p, "--branching", TreeConfig, "branching", "children per node", default=None,
           default_text="the current tree's", metavar="B")
    option(p, "--depth", TreeConfig, "depth", "tree depth", default=None, default_text="the current tree's",
           metavar="L")
    option(p, "--wait", AddConfig, "wait", "seconds to wait for another process writing DB",
           metavar="SECONDS")
    dask_option(p, "re-quantise the stored features")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    with open_database(args.db, writable=True, wait=args.wait) as db:
        old = db.vocabulary
        tree = TreeConfig(branching=args.branching or old.branching, depth=args.depth or old.depth,
                          sample=args.sample, seed=args.seed)
        if args.dask:
            from ..distributed import connect, dask_quantize

            with connect(args.dask) as client:
                rep = db.update_vocabulary(tree, show_progress=args.progress,
                                           quantize=lambda voc: dask_quantize(client, voc, db.config.beam))
        else:
            rep = db.update_vocabulary(tree, show_progress=args.progress)
    source = "descriptors read again from" if rep["descriptors"] == "images" else "stored descriptors of"
    args.out.info(f"{args.db}: vocabulary retrained on {rep['sample']} {source} "
                  f"{plural(rep['images'], 'image')} ({rep['words_before']} -> {rep['words']} words) in "
                  f"{rep['train_s']:.1f} s, re-indexed in {rep['requantise_s']:.1f} s")
    return 0
