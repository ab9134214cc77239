"""``vocabtree add-whole``: whole-image descriptors for a database made without them."""

from __future__ import annotations

import argparse

from ..config import AddConfig
from ..layouts import open_database
from .options import option
from .render import plural


def register(sub, common) -> None:
    p = sub.add_parser("add-whole", parents=[common],
                       help="give every image of a database its whole-image descriptor (query --whole)")
    p.add_argument("db", metavar="DB", help="database directory (any layout)")
    p.add_argument("--image-root", metavar="DIR",
                   help="where the images are now, when they moved since add (relative paths are looked up "
                        "under it)")
    option(p, "--wait", AddConfig, "wait", "seconds to wait for another process writing DB",
           metavar="SECONDS")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    with open_database(args.db, writable=True, wait=args.wait) as db:
        done = db.add_whole(image_root=args.image_root, show_progress=args.progress)
        if done:
            args.out.info(f"{args.db}: described {plural(done, 'image')} whole; query --whole only|fuse "
                          "ranks by them")
        else:
            args.out.info(f"{args.db}: every image has its whole-image descriptor already")
    return 0
