"""``vocabtree import-vocab``: a DBoW2/DBoW3/ORB-SLAM vocabulary converted to a vocabtree file."""

from __future__ import annotations

import argparse
import time

from ..config import FeatureConfig, choices_of
from ..errors import FormatError
from ..storage.store import kind_of
from ..vocab import Vocabulary, dbow_files
from .options import check_output

FORMATS = {"text": "ORB-SLAM text", "yaml": "DBoW2/DBoW3 YAML", "dbow3": "DBoW3 binary"}


def register(sub, common) -> None:
    p = sub.add_parser("import-vocab", parents=[common],
                       help="convert an ORB-SLAM (ORBvoc.txt), DBoW2/DBoW3 YAML or .dbow3 vocabulary")
    p.add_argument("input", metavar="IN", help="the vocabulary file (format recognised by content)")
    p.add_argument("-o", "--output", required=True, metavar="OUT.vtv", help="vocabtree vocabulary to write")
    p.add_argument("--feature", choices=choices_of(FeatureConfig, "kind"),
                   help="feature kind of its descriptors (default: from their type and length: "
                        "32 bytes ORB, 64 BRISK, 61 AKAZE, 128 floats SIFT)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    check_output(args.output, "vocabulary")
    kind = dbow_files.sniff(args.input)
    if kind is None:
        if kind_of(args.input) == "vocabulary":
            raise FormatError(f"{args.input} is a vocabtree vocabulary already")
        raise FormatError(f"{args.input}: not a DBoW2/DBoW3 or ORB-SLAM vocabulary")
    t0 = time.perf_counter()
    voc = Vocabulary.load_dbow(args.input, args.feature)
    read = time.perf_counter() - t0
    size = voc.save(args.output)
    h = voc.dbow or {"k": voc.branching, "L": voc.depth}
    args.out.info(f"{args.output}: {voc.n_words} words, {voc.n_nodes - 1} nodes ({voc.feature.kind}, "
                  f"k {h['k']}, L {h['L']}, {FORMATS[kind]}, read in {read:.2f} s), {size / 1e6:.1f} MB")
    return 0
