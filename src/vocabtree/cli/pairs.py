"""``vocabtree pairs``: every image's most similar other images, as a pair list for hloc/COLMAP."""

from __future__ import annotations

import argparse

from ..config import PairsConfig, QueryConfig, default
from ..errors import Error, ParameterError
from ..io import colmap, image_pairs, pair_results, write_pairs
from ..layouts import open_database
from .options import embed_config, embed_options, option, verify_config, verify_options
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
    embed_options(p)
    verify_options(p, default(PairsConfig, "query").verify)
    p.add_argument("--colmap", metavar="DATABASE.db",
                   help="the COLMAP database the images came from (add --colmap): with --write-matches")
    p.add_argument("--write-matches", action="store_true",
                   help="write each verified pair's inlier matches and two-view geometry into the "
                        "--colmap database, so 'colmap mapper' runs next without a matcher "
                        "(implies --verify)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.write_matches and not args.colmap:
        raise ParameterError("--write-matches writes into a COLMAP database: give --colmap DATABASE.db")
    if args.colmap and not args.write_matches:
        raise ParameterError("--colmap is the database --write-matches writes into; give --write-matches")
    verify = args.verify or args.write_matches
    config = PairsConfig(top=args.top, directed=args.directed,
                         query=QueryConfig(min_score=args.min_score, verify=verify,
                                           verify_top=args.verify_top, patience=args.patience,
                                           verify_config=verify_config(args), expand=args.expand,
                                           **embed_config(args)))
    with open_database(args.db) as db:
        if len(db) == 0:
            raise Error(f"{args.db}: the database holds no images; add some first")
        if not args.write_matches:
            n = write_pairs(image_pairs(db, config, show_progress=args.progress), args.output)
            args.out.info(f"{args.output}: {plural(n, 'pair')} of {plural(len(db), 'image')}")
            return 0
        ids = colmap.image_ids(args.colmap)
        names = {r["id"]: r["path"] for r in db.rows()}
        unknown = sorted(set(names.values()) - set(ids))
        if unknown:
            raise Error(f"{args.colmap}: no image named {unknown[0]!r} (of {len(unknown)} in {args.db}); "
                        "index it with add --colmap")
        found = list(pair_results(db, config, show_progress=args.progress))
        n = write_pairs(((names[a], names[b]) for a, b, _ in found), args.output)
        geometries = [colmap.TwoView(ids[names[a]], ids[names[b]], v.pairs, v.model, v.matrix)
                      for a, b, v in found
                      if v is not None and v.verified and v.model is not None and v.matrix is not None]
        written = colmap.write_two_view(args.colmap, geometries)
        args.out.info(f"{args.output}: {plural(n, 'pair')} of {plural(len(db), 'image')}; "
                      f"{args.colmap}: {plural(written, 'verified pair')} with matches and geometry")
    return 0
