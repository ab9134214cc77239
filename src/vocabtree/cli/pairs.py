"""``vocabtree pairs``: every image's most similar other images, as a pair list for hloc/COLMAP."""

from __future__ import annotations

import argparse

from ..config import PairsConfig, QueryConfig
from ..errors import Error
from ..io import image_pairs, write_pairs
from ..sharding import open_database
from .options import option, verify_config, verify_options
from .render import plural


def register(sub, common) -> None:
    p = sub.add_parser("pairs", parents=[common],
                       help="write every image's top-K other images as a pair list (hloc, COLMAP)")
    p.add_argument("db", metavar="DB", help="database directory")
    p.add_argument("-o", "--output", required=True, metavar="PAIRS.txt",
                   help="the pair list: 'name_a name_b' per line, names as the database holds them")
    option(p, "--top", PairsConfig, "top", "other images per image", metavar="K")
    p.add_argument("--directed", action="store_true",
                   help="K lines per image, in rank order (default: each unordered pair once)")
    option(p, "--min-score", QueryConfig, "min_score", "leave out neighbours scoring less",
           type=float, metavar="S")
    verify_options(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    config = PairsConfig(top=args.top, directed=args.directed,
                         query=QueryConfig(min_score=args.min_score, verify=args.verify,
                                           verify_top=args.verify_top, verify_config=verify_config(args)))
    with open_database(args.db) as db:
        if len(db) == 0:
            raise Error(f"{args.db}: the database holds no images; add some first")
        n = write_pairs(image_pairs(db, config, show_progress=args.progress), args.output)
        args.out.info(f"{args.output}: {plural(n, 'pair')} of {plural(len(db), 'image')}")
    return 0
