"""``vocabtree export-vocab``: a vocabulary written as ORB-SLAM text or DBoW3 binary."""

from __future__ import annotations

import argparse

from ..errors import Error, ParameterError
from ..layouts import open_database
from ..vocab import Vocabulary
from .options import check_output


def register(sub, common) -> None:
    p = sub.add_parser("export-vocab", parents=[common],
                       help="write a vocabulary as ORB-SLAM text (.txt) or DBoW3 binary (.dbow3)")
    p.add_argument("vocab", metavar="V.vtv", help="vocabtree vocabulary")
    p.add_argument("-o", "--output", required=True, metavar="OUT",
                   help="out.txt (ORB-SLAM2/3's ORBvoc.txt layout) or out.dbow3 (DBoW3)")
    p.add_argument("--database", metavar="DB",
                   help="take the word weights (idf) from this database (default: the vocabulary's "
                        "own, which only imported vocabularies have)")
    p.add_argument("--no-compress", dest="compress", action="store_false",
                   help="write .dbow3 uncompressed (default: QuickLZ, as DBoW3 writes it)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    check_output(args.output, "vocabulary", (".txt", ".dbow3"))
    voc = Vocabulary.load(args.vocab)
    weight = None
    if args.database:
        with open_database(args.database) as db:
            if db.vocabulary_digest != voc.digest:
                raise ParameterError(f"{args.database} was built with another vocabulary than {args.vocab}")
            if len(db) == 0:
                raise Error(f"{args.database}: the database holds no images, so every word weight (idf) "
                            "would be 0; add images first")
            weight = db.idf().astype("float64")
    voc.save_dbow(args.output, weight, args.compress)
    args.out.info(f"{args.output}: {voc.n_words} words, {voc.n_nodes - 1} nodes")
    return 0
