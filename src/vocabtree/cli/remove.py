"""``vocabtree remove``: images out of a database, by id or by path."""

from __future__ import annotations

import argparse
import re

from ..config import AddConfig
from ..errors import NotFound, ParameterError
from ..layouts import open_database
from .options import option
from .render import plural


def register(sub, common) -> None:
    p = sub.add_parser("remove", parents=[common], help="remove images from a database by id or path")
    p.add_argument("db", metavar="DB", help="database directory")
    p.add_argument("ids", nargs="*", metavar="ID", help="image ids (as query and list give them)")
    p.add_argument("--path", nargs="+", default=[], metavar="P",
                   help="remove the images added under these paths (exactly as given to add)")
    option(p, "--wait", AddConfig, "wait", "seconds to wait for another process writing DB",
           metavar="SECONDS")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if not args.ids and not args.path:
        raise ParameterError("remove: give image ids or --path")
    bad = [i for i in args.ids if not re.fullmatch(r"-?[0-9]+", i)]
    if bad:
        raise ParameterError(f"{bad[0]}: not an image id; to remove by path: --path {bad[0]}")
    with open_database(args.db, writable=True, wait=args.wait) as db:
        ids = {int(i) for i in args.ids}
        found = db.ids_of(args.path)
        missing = [p for p, i in found.items() if not i]
        if missing:
            raise NotFound(f"{args.db}: no image with path {', '.join(missing)}")
        ids.update(i for group in found.values() for i in group)
        db.remove(ids)
        args.out.info(f"{args.db}: removed {plural(len(ids), 'image')}; {len(db)} left")
    return 0
