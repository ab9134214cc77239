"""``vocabtree show``: a query beside its top results, inlier matches drawn."""

from __future__ import annotations

import argparse

from ..config import QueryConfig
from ..database import Database
from ..features import extract
from ..viz import draw_results
from .options import option


def register(sub) -> None:
    p = sub.add_parser("show", help="draw a query beside its top results with inlier matches")
    p.add_argument("db", metavar="DB", help="database directory")
    p.add_argument("query", metavar="QUERY", help="query image")
    p.add_argument("--top", type=int, default=5, metavar="K", help="results drawn (default 5)")
    p.add_argument("-o", "--output", required=True, metavar="OUT.png", help="picture to write (PNG, JPEG)")
    option(p, "--verify-top", QueryConfig, "verify_top", "candidates verified", metavar="N")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    with Database.open(args.db) as db:
        feats = extract(args.query, db.vocabulary.feature)
        hits = db.query(feats, top=args.top, verify=True, verify_top=max(args.verify_top, args.top))
        draw_results(args.query, hits, args.output, feats.xy, [db.keypoints(h.id)["xy"] for h in hits])
    print(f"{args.output}: {args.query} and its top {len(hits)} results")
    return 0
