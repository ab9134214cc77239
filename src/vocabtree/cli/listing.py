"""``vocabtree list``: the images of a database."""

from __future__ import annotations

import argparse

from ..config import ListConfig
from ..layouts import open_database
from .options import option
from .render import json_line


def register(sub, common) -> None:
    p = sub.add_parser("list", parents=[common], help="list a database's images (id, path, features, added)")
    p.add_argument("db", metavar="DB", help="database directory")
    p.add_argument("--json", action="store_true", help="one JSON object per image and line")
    option(p, "--offset", ListConfig, "offset", "skip the first N images", metavar="N")
    option(p, "--limit", ListConfig, "limit", "list at most N images", default_text="all", metavar="N")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    page = ListConfig(offset=args.offset, limit=args.limit)
    with open_database(args.db) as db:
        total = len(db)
        rows = db.rows(offset=page.offset, limit=page.limit)
    if total == 0:
        args.out.cause(f"{args.db}: the database holds no images")
        return 1
    if not args.json and rows:
        print(f"{'id':>7s}  {'features':>8s}  {'added':20s}  path")
    for r in rows:
        if args.json:
            json_line(r)
        else:
            print(f"{r['id']:7d}  {r['n_features']:8d}  {r['added_at']:20s}  {r['path']}")
    return 0
