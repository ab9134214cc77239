"""``vocabtree info``: a database's (or a vocabulary's) figures as JSON."""

from __future__ import annotations

import argparse
import json

from ..errors import FormatError
from ..layouts import open_database
from ..storage.store import kind_of, not_a
from ..vocab import Vocabulary


def register(sub, common) -> None:
    p = sub.add_parser("info", parents=[common], help="print a database's (or vocabulary's) figures as JSON")
    p.add_argument("db", metavar="DB", help="database directory or vocabulary file")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    kind = kind_of(args.db)
    if kind == "vocabulary":
        info = Vocabulary.load(args.db).info(args.db)
    elif kind in ("database", "sharded"):
        with open_database(args.db) as db:
            info = db.info()
    else:
        raise FormatError(not_a(args.db, "database"))
    print(json.dumps(info, indent=2))
    return 0
