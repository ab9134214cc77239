"""``vocabtree query``: the database images most similar to each query image."""

from __future__ import annotations

import argparse
from contextlib import ExitStack
from pathlib import Path

from ..config import QueryConfig, SequenceConfig
from ..database import Index
from ..errors import Error, ImageError
from ..features import frames, list_images
from ..layouts import open_database
from ..loops import SequenceMatcher
from .options import (
    check_database,
    dask_option,
    embed_config,
    embed_options,
    option,
    sequence_config,
    verify_config,
    verify_options,
    views_option,
    whole_option,
)
from .render import error, hit_lines, json_line


def register(sub, common) -> None:
    p = sub.add_parser("query", parents=[common], help="find the database images most similar to each query")
    p.add_argument("db", metavar="DB", help="database directory")
    p.add_argument("images", nargs="+", metavar="IMAGES",
                   help="query images; with --sequence one query traversal: a folder of frames (numbers "
                        "in names by value), @listfile or video")
    option(p, "--top", QueryConfig, "top", "results per query", metavar="K")
    p.add_argument("--json", action="store_true", help="one JSON object per query and line")
    option(p, "--score", QueryConfig, "score", "score; none: the database's")
    option(p, "--stop-words", QueryConfig, "stop_words", "ignore the N most frequent words (faster, "
           "approximate)", metavar="N")
    option(p, "--min-score", QueryConfig, "min_score", "leave out results scoring less; an image that "
           "shares no word with the query is never a result", type=float, metavar="S")
    embed_options(p)
    verify_options(p)
    views_option(p)
    whole_option(p)
    dask_option(p, "score on shards each opened once on a worker (verification where the keypoints are)")
    option(p, "--sequence", SequenceConfig, "length", "answer each frame of a query traversal from its "
           "latest N frames against the database as the reference traversal, in id order "
           "(docs/sequences.md)",
           default=None, default_text="off: each image alone", metavar="N")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    check_database(args.db)
    paths: list[str] = []
    if args.sequence:
        if len(args.images) != 1:
            raise Error(f"--sequence takes one query traversal (a folder, @listfile or video), not "
                        f"{len(args.images)} arguments")
    elif not (paths := list_images(args.images)):
        raise Error(f"{' '.join(args.images)}: no image files found")
    config = QueryConfig(top=args.top, score=args.score, stop_words=args.stop_words, min_score=args.min_score,
                         verify=args.verify, verify_top=args.verify_top, patience=args.patience,
                         verify_config=verify_config(args),
                         expand=args.expand, affine_views=args.affine_views, **embed_config(args))
    with ExitStack() as stack:
        db = stack.enter_context(open_database(args.db, dask=args.dask))
        if len(db) == 0:
            raise Error(f"{args.db}: the database holds no images; add some first")
        if args.sequence:
            return sequence_answers(db, args.images[0], sequence_config(args.sequence, args.whole), config,
                                    args)
        return _answer(db, paths, config, args)


def _answer(db: Index, paths: list[str], config: QueryConfig, args: argparse.Namespace) -> int:
    failed = answered = 0
    for path in paths:
        try:
            hits = db.query(path, config)
        except ImageError as e:
            error(e)
            failed += 1
            continue
        answered += bool(hits)
        if args.json:
            json_line({"query": path, "results": [h.to_json(args.verify) for h in hits]})
        else:
            print(path)
            if hits:
                print("\n".join(hit_lines(hits, args.verify)))
        if not hits:
            args.out.cause(f"{path}: no match ({_why_none(args)})")
    return 1 if failed or not answered else 0


def sequence_answers(db: Index, source: str, config: SequenceConfig, query: QueryConfig,
                     args: argparse.Namespace) -> int:
    """Each frame of ``source`` answered by a :class:`SequenceMatcher`: a JSON line (or a text
    line) a frame, as it comes."""
    matcher = SequenceMatcher(db, config, query)
    answered = 0
    for fr in frames(source, 1):
        if isinstance(fr.image, ImageError):
            a = matcher.gap(str(fr.image))
        else:  # files as query reads them, video frames as decoded
            a = matcher.process(fr.name if Path(fr.name).is_file() else fr.image)
        answered += a.match is not None
        if a.reason:
            args.out.warning(f"{fr.name}: {a.reason}")
        if args.json:
            json_line(a.to_json(fr.name))
        elif a.match is not None:
            s = a.single
            single = "none" if s is None else f"{s.path} ({s.score:.4f})"
            print(f"{a.frame}\t{fr.name}\t{a.path}\tscore {a.score:.3f}\tspeed {a.speed:+.2f}"
                  f"\t{a.frames} frames\tsingle {single}")
    if not answered:
        args.out.cause(f"{source}: no frame could be answered")
    return 0 if answered else 1


def _why_none(args: argparse.Namespace) -> str:
    if args.min_score is not None:
        return f"no result scores --min-score {args.min_score} or more"
    stop = f" outside the {args.stop_words} most frequent" if args.stop_words else ""
    return f"no database image shares a visual word{stop} with it"
