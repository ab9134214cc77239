"""``vocabtree list``: the images of a database."""

from __future__ import annotations

import argparse

from ..sharding import open_database
from .render import json_line


def register(sub, common) -> None:
    p = sub.add_parser("list", parents=[common], help="list a database's images (id, path, features, added)")
    p.add_argument("db", metavar="DB", help="database directory")
    p.add_argument("--json", action="store_true", help="one JSON object per image and line")
    p.add_argument("--offset", type=int, default=0, metavar="N", help="skip the first N images (default 0)")
    p.add_argument("--limit", type=int, default=None, metavar="N",
                   help="list at most N images (default: all)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    with open_database(args.db) as db:
        rows = db.list(offset=max(args.offset, 0), limit=args.limit)
    for r in rows:
        if args.json:
            json_line(r)
        else:
            print(f"{r['id']:7d}  {r['n_features']:5d}  {r['added_at']}  {r['path']}")
    return 0
