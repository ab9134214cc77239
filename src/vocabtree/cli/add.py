"""``vocabtree add``: images into a database, created when missing."""

from __future__ import annotations

import argparse
import time

from ..config import SCORES, WEIGHTINGS, AddConfig, IndexConfig
from ..database import Database
from ..errors import Error
from ..features import list_images
from ..storage import is_database
from .options import option
from .render import warning


def register(sub) -> None:
    p = sub.add_parser("add", help="add images to a database (created when missing)")
    p.add_argument("db", metavar="DB", help="database directory")
    p.add_argument("images", nargs="+", metavar="IMAGES", help="images to add")
    p.add_argument("--vocab", metavar="VOCAB", help="vocabulary file (required to create DB)")
    option(p, "--weighting", IndexConfig, "weighting", "word weighting of a new database", choices=WEIGHTINGS)
    option(p, "--score", IndexConfig, "score", "default score of a new database", choices=SCORES)
    option(p, "--score-levels", IndexConfig, "score_levels",
           "tree levels scored in a new database, deepest first", metavar="N")
    option(p, "--beam", IndexConfig, "beam", "beam width of the tree descent in a new database; 1: greedy",
           metavar="W")
    option(p, "--batch-size", AddConfig, "batch_size", "images per atomic commit", metavar="N")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    paths = list_images(args.images)
    if is_database(args.db):
        db = Database.open(args.db, writable=True)
    else:
        if not args.vocab:
            raise Error(f"{args.db}: no such database; give --vocab VOCAB to create it")
        db = Database.create(args.db, args.vocab, IndexConfig(
            weighting=args.weighting, score=args.score, score_levels=args.score_levels, beam=args.beam))
    t0 = time.perf_counter()
    with db:
        rep = db.add(paths, AddConfig(batch_size=args.batch_size), show_progress=args.progress)
        total = len(db)
    dt = time.perf_counter() - t0
    print(f"{args.db}: added {len(rep.ids)} images in {dt:.1f} s "
          f"({len(rep.duplicates)} already indexed, {len(rep.skipped)} skipped); {total} in all")
    for _name, reason in rep.skipped:
        warning(f"skipped: {reason}")
    return 1 if rep.skipped else 0
