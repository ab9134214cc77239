"""``vocabtree train``: a vocabulary tree from images."""

from __future__ import annotations

import argparse
import time

from ..config import FeatureConfig, TreeConfig
from ..errors import Error
from ..features import list_images
from ..vocab import Vocabulary
from .options import feature_options, option, tree_options


def register(sub) -> None:
    p = sub.add_parser("train", help="train a vocabulary tree from images")
    p.add_argument("images", nargs="+", metavar="IMAGES", help="images to train on")
    p.add_argument("-o", "--output", required=True, metavar="VOCAB", help="vocabulary file to write")
    feature_options(p)
    tree_options(p)
    option(p, "--sample", TreeConfig, "sample", "descriptors kept for training, sampled uniformly",
           metavar="N")
    option(p, "--max-iter", TreeConfig, "max_iter", "cap on Lloyd iterations per node", metavar="N")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    paths = list_images(args.images)
    if not paths:
        raise Error("train: no images given")
    t0 = time.perf_counter()
    tree = TreeConfig(branching=args.branching, depth=args.depth, sample=args.sample,
                      max_iter=args.max_iter, seed=args.seed)
    feature = FeatureConfig(kind=args.feature, max_features=args.max_features)
    voc = Vocabulary.train(paths, tree, feature=feature, show_progress=args.progress)
    size = voc.save(args.output)
    m = voc.meta
    print(f"{args.output}: {voc.n_words} words (branching {voc.branching}, depth {voc.depth}, "
          f"{voc.feature.kind}) from {m['n_train_descriptors']} descriptors of "
          f"{m['n_train_items']} images, {size / 1e6:.1f} MB, {time.perf_counter() - t0:.1f} s")
    return 0
