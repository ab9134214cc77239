"""``vocabtree show``: a query beside its top results, inlier matches drawn."""

from __future__ import annotations

import argparse

from ..config import QueryConfig, VerifyConfig
from ..features.views import extract_views
from ..layouts import open_database
from ..viz import draw_results
from .options import PICTURES, check_database, check_output, option, views_option


def register(sub, common) -> None:
    p = sub.add_parser("show", parents=[common],
                       help="draw a query beside its top results with inlier matches")
    p.add_argument("db", metavar="DB", help="database directory")
    p.add_argument("query", metavar="QUERY", help="query image")
    option(p, "--top", QueryConfig, "top", "results drawn", default=5, metavar="K")
    p.add_argument("-o", "--output", required=True, metavar="OUT.png", help="picture to write (PNG, JPEG)")
    option(p, "--verify-top", QueryConfig, "verify_top", "candidates verified", metavar="N")
    option(p, "--min-inliers", VerifyConfig, "min_inliers", "inliers of a verified homography", metavar="N")
    views_option(p)
    p.add_argument("--image-root", metavar="DIR",
                   help="where the database's images are now, when they moved (default: their paths "
                        "as given to add, relative ones from the directory add ran in)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    check_output(args.output, "image", PICTURES)
    check_database(args.db)
    config = QueryConfig(top=args.top, verify=True, verify_top=max(args.verify_top, args.top), patience=0,
                         verify_config=VerifyConfig(min_inliers=args.min_inliers),
                         affine_views=args.affine_views)
    with open_database(args.db) as db:
        feats = extract_views(args.query, db.vocabulary.feature, args.affine_views)
        hits = db.query(feats, config)
        files = [db.locate(h.id, args.image_root) for h in hits]
        unreadable = draw_results(args.query, hits, args.output, feats.xy,
                                  [db.keypoints(h.id)["xy"] for h in hits], files)
    for reason in unreadable:
        args.out.cause(f"drawn as a grey box: {reason}")
    args.out.wrote(args.output, f"{args.query} and its top {len(hits)} results")
    return 1 if unreadable else 0
