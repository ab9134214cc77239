"""``vocabtree train``: a vocabulary tree from images."""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterable

import numpy as np

from ..config import FeatureConfig, TreeConfig
from ..io import colmap
from ..progress import progress
from ..vocab import Vocabulary
from .options import check_output, dask_option, feature_options, images_or_colmap, option, tree_options
from .render import plural


def register(sub, common) -> None:
    p = sub.add_parser("train", parents=[common], help="train a vocabulary tree from images")
    p.add_argument("images", nargs="*", metavar="IMAGES", help="images to train on")
    p.add_argument("--colmap", metavar="DATABASE.db",
                   help="train on the SIFT features a COLMAP database stores instead (no image is read; "
                        "--feature sift or rootsift)")
    p.add_argument("-o", "--output", required=True, metavar="VOCAB", help="vocabulary file to write")
    feature_options(p)
    tree_options(p)
    option(p, "--sample", TreeConfig, "sample", "descriptors kept for training, sampled uniformly",
           metavar="N")
    option(p, "--max-iter", TreeConfig, "max_iter", "cap on Lloyd iterations per node", metavar="N")
    option(p, "--centres", TreeConfig, "centres", "how float centres are stored: exact (float32), float16 "
           "(half the room), uint8 (a quarter, SIFT only); rounding costs corridor recall@1 about 0.02 "
           "(docs/tuning.md)")
    dask_option(p, "extract the sample's features")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    check_output(args.output, "vocabulary")
    paths = images_or_colmap(args, "train on")
    t0 = time.perf_counter()
    skipped: list[str] = []
    tree = TreeConfig(branching=args.branching, depth=args.depth, sample=args.sample,
                      max_iter=args.max_iter, seed=args.seed, centres=args.centres)
    feature = FeatureConfig(kind=args.feature, max_features=args.max_features,
                                first_octave=args.first_octave)
    if args.colmap:
        colmap.check_kind(feature.kind)  # before any work
        stream: Iterable[np.ndarray] = (im.features.descriptors
                                        for im in colmap.images(args.colmap, feature.kind))
        voc = Vocabulary.train(progress(stream, total=len(colmap.image_ids(args.colmap)), desc="features",
                                        enabled=args.progress), tree, feature=feature,
                               show_progress=args.progress)
    elif args.dask:
        from ..distributed import connect, descriptors_on

        with connect(args.dask) as client:
            stream = progress(descriptors_on(client, paths, feature, skipped), total=len(paths),
                              desc="features", enabled=args.progress)
            voc = Vocabulary.train(stream, tree, feature=feature, show_progress=args.progress)
    else:
        voc = Vocabulary.train(paths, tree, feature=feature, show_progress=args.progress)
        skipped = voc.meta["skipped"]
    size = voc.save(args.output)
    m = voc.meta
    args.out.info(f"{args.output}: {voc.n_words} words (branching {voc.branching}, depth {voc.depth}, "
          f"{voc.feature.kind}) from {m['n_train_descriptors']} descriptors of "
          f"{plural(m['n_train_items'], 'image')}, {size / 1e6:.1f} MB, {time.perf_counter() - t0:.1f} s"
          + (f" ({len(skipped)} skipped)" if skipped else ""))
    for reason in skipped:
        args.out.cause(f"skipped: {reason}")
    return 1 if skipped else 0
