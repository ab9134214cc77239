"""``vocabtree demo``: the whole job on photos that ship with scikit-image."""

from __future__ import annotations

import argparse

from ..config import FeatureConfig, TreeConfig
from ..demo import run_demo
from .options import option


def register(sub, common) -> None:
    p = sub.add_parser("demo", parents=[common], help="build, query and score a database of bundled photos")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    option(p, "--feature", FeatureConfig, "kind", "features extracted")
    option(p, "--seed", TreeConfig, "seed", "seed of the views and the vocabulary", metavar="S")
    p.add_argument("--keep", metavar="DIR", help="keep the demo's images and database in DIR")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    return run_demo(feature=args.feature, seed=args.seed, as_json=args.json, keep=args.keep,
                    show_progress=args.progress)
