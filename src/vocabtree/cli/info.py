"""``vocabtree info``: a database's (or a vocabulary's) figures as JSON."""

from __future__ import annotations

import argparse
import json
import os

from ..database import Database
from ..vocab import Vocabulary


def register(sub) -> None:
    p = sub.add_parser("info", help="print a database's (or vocabulary's) figures as JSON")
    p.add_argument("db", metavar="DB", help="database directory or vocabulary file")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if os.path.isfile(args.db):
        info = Vocabulary.load(args.db).info(args.db)
    else:
        with Database.open(args.db) as db:
            info = db.info()
    print(json.dumps(info, indent=2))
    return 0
