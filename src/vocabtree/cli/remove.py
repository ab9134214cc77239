"""``vocabtree remove``: images out of a database, by id."""

from __future__ import annotations

import argparse

from ..database import Database


def register(sub) -> None:
    p = sub.add_parser("remove", help="remove images from a database by id")
    p.add_argument("db", metavar="DB", help="database directory")
    p.add_argument("ids", nargs="+", type=int, metavar="ID", help="image ids (as query results give them)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    with Database.open(args.db, writable=True) as db:
        db.remove(args.ids)
        print(f"{args.db}: removed {len(set(args.ids))} images; {len(db)} left")
    return 0
