"""``vocabtree query``: the database images most similar to each query image."""

from __future__ import annotations

import argparse

from ..config import SCORES, QueryConfig
from ..database import Database
from ..errors import ImageError
from ..features import list_images
from .options import option, verify_config, verify_options
from .render import error, hit_json, hit_line, json_line


def register(sub) -> None:
    p = sub.add_parser("query", help="find the database images most similar to each query")
    p.add_argument("db", metavar="DB", help="database directory")
    p.add_argument("images", nargs="+", metavar="IMAGES", help="query images")
    option(p, "--top", QueryConfig, "top", "results per query", metavar="K")
    p.add_argument("--json", action="store_true", help="one JSON object per query and line")
    option(p, "--score", QueryConfig, "score", "score; none: the database's", choices=SCORES)
    option(p, "--stop-words", QueryConfig, "stop_words", "ignore the N most frequent words (faster, "
           "approximate)", metavar="N")
    verify_options(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    paths = list_images(args.images)
    status = 0
    config = QueryConfig(top=args.top, score=args.score, stop_words=args.stop_words, verify=args.verify,
                         verify_top=args.verify_top, verify_config=verify_config(args))
    with Database.open(args.db) as db:
        for path in paths:
            try:
                hits = db.query(path, config)
            except ImageError as e:
                error(e)
                status = 1
                continue
            if args.json:
                json_line({"query": path, "results": [hit_json(h, args.verify) for h in hits]})
            else:
                print(path)
                for rank, h in enumerate(hits, 1):
                    print(hit_line(rank, h, args.verify))
    return status
