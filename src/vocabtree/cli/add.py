"""``vocabtree add``: images into a database, created when missing."""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager

from ..config import AddConfig, IndexConfig, choices_of, default
from ..database import Index
from ..errors import Error, ParameterError
from ..io import colmap
from ..layouts import open_or_create
from ..storage.store import kind_of
from .options import dask_option, images_or_colmap, option, shown
from .render import plural

#: Settings fixed when a database is created: (option, IndexConfig field, help).
FIXED = (("--weighting", "weighting", "word weighting"), ("--score", "score", "default score"),
         ("--score-levels", "score_levels", "tree levels scored, deepest first"),
         ("--beam", "beam", "beam width of the tree descent; 1: greedy"),
         ("--keypoints", "keypoints", "what is kept for verification: compact (float descriptors as "
          "16-byte codes; update-vocab reads the images again) or full (the descriptors)"),
         ("--idf", "idf", "where word weights come from: images (the database's own, following every "
          "change) or vocabulary (the weights it carries: fixed, so shards score alone)"))


def register(sub, common) -> None:
    p = sub.add_parser("add", parents=[common], help="add images to a database (created when missing)")
    p.add_argument("db", metavar="DB", help="database directory (created when missing)")
    p.add_argument("images", nargs="*", metavar="IMAGES", help="images to add")
    p.add_argument("--colmap", metavar="DATABASE.db",
                   help="index the images of a COLMAP database from its stored SIFT features instead "
                        "(no image is read; names as COLMAP has them; a rootsift or sift vocabulary)")
    p.add_argument("--vocab", metavar="VOCAB",
                   help="vocabulary file: required to create DB; an existing DB accepts only its own")
    for flag, name, what in FIXED:
        kw = {} if choices_of(IndexConfig, name) else {"metavar": "N"}
        option(p, flag, IndexConfig, name, f"{what} (a new database's: fixed at creation, so an existing "
               "database refuses a different value)", default=None,
               default_text=shown(default(IndexConfig, name)), **kw)
    p.add_argument("--whole", action="store_true", default=None,
                   help="a new database also keeps each image's whole-image descriptor (HOG + DenseVLAD, "
                        "about 16.6 kB an image), which query --whole ranks by: other seasons, frames "
                        "too small for local features (docs/conditions.md); fixed at creation")
    option(p, "--batch-size", AddConfig, "batch_size", "images per atomic commit", metavar="N")
    option(p, "--wait", AddConfig, "wait", "seconds to wait for another process writing DB; 0: fail "
           "at once", metavar="SECONDS")
    option(p, "--shards", AddConfig, "shards", "create DB as K shards sharing the vocabulary (ids and "
           "scores stay global; fixed at creation)", default_text="one plain database", metavar="K")
    dask_option(p, "read, extract and quantise the images")
    p.set_defaults(run=run)


def _check_fixed(db: Index, args: argparse.Namespace) -> None:
    """Refuse options that differ from what the database was created with (exit status 2)."""
    given = {name: getattr(args, name) for _, name, _ in FIXED} | {"whole": args.whole}
    for name, have, want in db.differences(args.vocab, **given):
        if name == "vocabulary":
            raise ParameterError(f"{args.db}: --vocab {args.vocab} is not this database's vocabulary "
                                 f"(sha256 {str(have)[:12]}…, fixed at creation)")
        raise ParameterError(f"{args.db}: --{name.replace('_', '-')} {want} differs from the database's "
                             f"{have}, which is fixed at creation")


@contextmanager
def _unless_empty(db: Index, created: bool) -> Iterator[None]:
    """Close ``db`` at the end; a database this run created is deleted when it holds no image
    (every input skipped or refused): a run that indexed nothing leaves nothing behind."""
    try:
        yield
    finally:
        if created and len(db) == 0:
            db.destroy()
        else:
            db.close()


def run(args: argparse.Namespace) -> int:
    out = args.out
    paths = images_or_colmap(args, "add")
    if args.colmap:
        colmap.connect(args.colmap).close()  # a bad file is refused before a database is made
    missing = kind_of(args.db) == "missing"
    if missing and not args.vocab:
        raise Error(f"{args.db}: no such database; give --vocab VOCAB to create it")
    given = {name: getattr(args, name) for _, name, _ in FIXED if getattr(args, name) is not None}
    if args.whole:
        given["whole"] = True
    db = open_or_create(args.db, args.vocab, IndexConfig(**given), shards=args.shards, wait=args.wait)
    t0 = time.perf_counter()
    if args.colmap:
        with _unless_empty(db, missing):
            _check_fixed(db, args)
            ids, known = colmap.add_from(db, args.colmap, AddConfig(batch_size=args.batch_size).batch_size,
                                         args.progress)
            total = len(db)
        out.info(f"{args.db}: added {plural(len(ids), 'image')} of {args.colmap} in "
                 f"{time.perf_counter() - t0:.1f} s ({known} already indexed); {total} in all")
        return 0 if ids or known else 1
    with ExitStack() as stack:
        stack.enter_context(_unless_empty(db, missing))
        _check_fixed(db, args)
        extract = None
        if args.dask:
            from ..distributed import connect, dask_extract

            extract = dask_extract(stack.enter_context(connect(args.dask)), db.vocabulary, db.config.beam)
        rep = db.add(paths, AddConfig(batch_size=args.batch_size), show_progress=args.progress,
                     extract=extract)
        total = len(db)
    dt = time.perf_counter() - t0
    updated = f", {len(rep.updated)} updated" if rep.updated else ""
    out.info(f"{args.db}: added {plural(len(rep.ids), 'image')} in {dt:.1f} s{updated} "
             f"({len(rep.duplicates)} already indexed, {len(rep.skipped)} skipped); {total} in all")
    for name, old, new in rep.updated:
        out.info(f"updated: {name} (changed on disk): id {old} replaced by {new}")
    if rep.duplicates:
        out.detail("\n".join(f"already indexed: {name} (image {i})" for name, i in rep.duplicates))
    for _name, reason in rep.skipped:
        out.cause(f"skipped: {reason}")
    if missing and total == 0:
        out.info(f"{args.db}: not created, since nothing was indexed")
    return 1 if rep.skipped or not (rep.ids or rep.duplicates) else 0
