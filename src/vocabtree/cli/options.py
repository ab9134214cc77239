"""Command-line options built from :mod:`vocabtree.config`: each default is read from its config
class, so the CLI never types one again, and every help text states it."""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from ..config import (
    DASK_LOCAL_PER_CORE,
    SEQUENCE_WHOLE,
    FeatureConfig,
    QueryConfig,
    SequenceConfig,
    TreeConfig,
    VerifyConfig,
    check,
    choices_of,
    default,
    kind_of_field,
)
from ..errors import Error, FormatError, ParameterError, describe
from ..features import list_images
from ..features.decode import IMAGE_EXTENSIONS
from ..storage.store import kind_of, not_a
from ..viz import check_plotting

#: Picture formats the commands write.
PICTURES = (".png", ".jpg", ".jpeg")


def shown(value: object) -> str:
    """A default as help texts show it."""
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    return "none" if value is None else str(value)


def checked(cls: type, name: str) -> Callable[[str], object]:
    """An argparse ``type`` for field ``name`` of ``cls``: the text parsed as the field's number
    kind, then held to the field's rule (:func:`vocabtree.config.check`), so a bad value is a
    usage error (exit status 2) before any work."""
    kind = kind_of_field(cls, name)

    def parse(text: str) -> object:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"not {'an integer' if kind is int else 'a number'}: {text!r}") from None
        try:
            check(cls, name, value)
        except ParameterError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        return value

    parse.__name__ = kind.__name__
    return parse


def option(p: argparse.ArgumentParser, flag: str, cls: type, name: str, help: str, **kw) -> None:
    """``flag`` whose default is field ``name`` of config class ``cls``, its help ending in it
    (or in ``default_text``); numbers are checked against the field's rule as they are parsed,
    and a field with a list of values (:func:`~vocabtree.config.rules.one_of`) offers it."""
    value = kw.pop("default", default(cls, name))
    if "choices" not in kw and (listed := choices_of(cls, name)) is not None:
        kw["choices"] = listed
    text = kw.pop("default_text", shown(value))
    numeric = kind_of_field(cls, name) in (int, float)
    if "choices" not in kw and kw.get("type") in (None, int, float) and numeric:
        kw["type"] = checked(cls, name)
    p.add_argument(flag, default=value, help=f"{help} (default {text})", dest=kw.pop("dest", None)
                   or flag.lstrip("-").replace("-", "_"), **kw)


def feature_options(p: argparse.ArgumentParser, what: str = "features extracted") -> None:
    option(p, "--feature", FeatureConfig, "kind", what)
    option(p, "--max-features", FeatureConfig, "max_features", "features kept per image, strongest and "
           "spread over the image", metavar="N")
    option(p, "--first-octave", FeatureConfig, "first_octave", "where SIFT's scale space starts: -1 at the "
           "image doubled (OpenCV's own), 0 at the image itself (a quarter of the cost, fewer fine "
           "features; docs/tuning.md)", choices=(-1, 0), type=int, metavar="{-1,0}")


def tree_options(p: argparse.ArgumentParser) -> None:
    option(p, "--branching", TreeConfig, "branching", "children per tree node", metavar="B")
    option(p, "--depth", TreeConfig, "depth", "tree depth; nodes of one distinct descriptor stay leaves",
           metavar="L")
    option(p, "--seed", TreeConfig, "seed", "random seed of the k-means; same images and seed, same tree",
           metavar="S")


def verify_options(p: argparse.ArgumentParser, verify: bool = default(QueryConfig, "verify")) -> None:
    """--verify/--no-verify (default ``verify``), how many candidates, acceptance, expansion."""
    p.add_argument("--verify", action=argparse.BooleanOptionalAction, default=verify,
                   help="verify the top candidates geometrically (homography or fundamental "
                        f"matrix) and re-rank: verified first, by inliers (default {shown(verify)})")
    option(p, "--verify-top", QueryConfig, "verify_top", "candidates verified", metavar="N")
    patience_option(p)
    option(p, "--min-inliers", VerifyConfig, "min_inliers", "inliers of a verified homography", metavar="N")
    option(p, "--min-inliers-fundamental", VerifyConfig, "min_inliers_fundamental",
           "inliers of a verified fundamental matrix", metavar="N")
    option(p, "--expand", QueryConfig, "expand", "average query expansion: the query's words and those of "
           "its best N verified results score the database again (0: off)", metavar="N")


def patience_option(p: argparse.ArgumentParser) -> None:
    """--patience: verification stops when it knows (QueryConfig.patience)."""
    option(p, "--patience", QueryConfig, "patience", "verification stops after N candidates in a row "
           "without spatial evidence, and query expansion then runs only if a tried candidate had "
           "evidence but did not verify (0: all --verify-top verified, expansion always)", metavar="N")


def embed_options(p: argparse.ArgumentParser) -> None:
    """--embed-top and --embed-weight: the Hamming embedding's re-ranking of the shortlist."""
    option(p, "--embed-top", QueryConfig, "embed_top", "candidates ranked again by Hamming embedding "
           "(float descriptors; 0: off)", metavar="N")
    option(p, "--embed-weight", QueryConfig, "embed_weight", "weight of the bag-of-words score beside "
           "the embedding similarity, both standardised against the shortlist", metavar="W")


def views_option(p: argparse.ArgumentParser) -> None:
    """--affine-views: verification against tilted views of the query (ASIFT)."""
    option(p, "--affine-views", QueryConfig, "affine_views", "verify the candidates the query does not "
           "verify against N views of it tilted by 2 (ASIFT: photos 45-70 degrees off its axis), "
           "180/N degrees apart; costs N extractions a query (0: off)", metavar="N")


def whole_option(p: argparse.ArgumentParser) -> None:
    """--whole: the whole-image stage of a query (docs/conditions.md)."""
    option(p, "--whole", QueryConfig, "whole", "whole-image descriptors (HOG + DenseVLAD): 'only' ranks by "
           "them instead of the bag of words (another season, frames too small for local features), "
           "'fuse' adds them to its scores; the database must hold them (add --whole)")


def embed_config(args: argparse.Namespace) -> dict:
    """The QueryConfig fields that :func:`embed_options` parsed."""
    return {"embed_top": args.embed_top, "embed_weight": args.embed_weight,
            **({"whole": args.whole} if hasattr(args, "whole") else {})}


def verify_config(args: argparse.Namespace) -> VerifyConfig:
    """The verification settings that :func:`verify_options` parsed."""
    return VerifyConfig(min_inliers=args.min_inliers, min_inliers_fundamental=args.min_inliers_fundamental)


def dask_option(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--dask", metavar="ADDRESS", type=_dask_address,
                   help=f"{what} on a Dask cluster: local (one worker process per core), local:N (at most "
                        f"{DASK_LOCAL_PER_CORE} a core), or a scheduler's tcp://host:port "
                        "(default: in this process)")


def _dask_address(text: str) -> str:
    """``--dask``'s address, its form checked before any work (:func:`local_workers`)."""
    from ..distributed.cluster import local_workers

    try:
        local = local_workers(text)
    except ParameterError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix(f"--dask {text}: ")) from None
    if not local and "://" not in text:
        raise argparse.ArgumentTypeError("give local, local:N or a scheduler address tcp://host:port")
    return text


def images_or_colmap(args: argparse.Namespace, what: str) -> list[str]:
    """The image files of ``args.images``, or none with ``--colmap`` (which reads a COLMAP
    database instead, so it takes neither IMAGES nor ``--dask``); ``what``: "add", "train on"."""
    if args.colmap and (args.images or args.dask):
        raise ParameterError("--colmap reads the COLMAP database's features: give no IMAGES nor --dask")
    if not args.colmap and not args.images:
        raise ParameterError(f"give IMAGES to {what}, or --colmap DATABASE.db")
    if args.colmap:
        return []
    paths = list_images(args.images)
    if not paths:
        raise Error(f"{' '.join(args.images)}: no image files found")
    return paths


def check_database(path: str | os.PathLike) -> None:
    """Refuse, before any work, a DB argument that holds no database: an image (arguments
    swapped) is named as one, anything else as :func:`~vocabtree.storage.store.not_a` says."""
    if kind_of(path) in ("database", "sharded"):
        return
    if Path(path).is_file() and Path(path).suffix.lower() in IMAGE_EXTENSIONS:
        raise FormatError(f"{path} is an image, not a database (the database comes first: "
                          "vocabtree COMMAND DB IMAGES)")
    raise FormatError(not_a(path, "database"))


def check_plot(path: str | os.PathLike) -> None:
    """Refuse a ``--plot`` before any work: a path that could not be written, or no matplotlib."""
    check_output(path, "plot", PICTURES)
    check_plotting()


def check_output(path: str | os.PathLike, what: str, suffixes: tuple[str, ...] = ()) -> None:
    """Refuse, before any work, an output file that could not be written: a directory, a missing
    or read-only folder, a file inside a database (whose files only the database writes), or
    (given ``suffixes``) an extension that is not one of them."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    inside = next((d for d in (parent, *parent.resolve().parents)
                   if kind_of(d) in ("database", "sharded")), None)
    reason = None
    if inside is not None:
        reason = f"inside the database {inside}; write it elsewhere"
    elif p.is_dir():
        reason = "is a directory; give a file name"
    elif not parent.is_dir():
        reason = f"no such directory {parent}"
    elif not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        reason = "permission denied"
    elif suffixes and p.suffix.lower() not in suffixes:
        reason = f"unknown extension; use {', '.join(suffixes)}"
    if reason:
        raise Error(describe(p, f"cannot write the {what} ({reason})"))


def sequence_config(length: int, whole: str) -> SequenceConfig:
    """The sequence settings of ``--sequence N``: SeqSLAM's with the route held through stops
    over whole-image scores (:data:`~vocabtree.config.SEQUENCE_WHOLE`), the measured defaults
    over the bag of words'."""
    return replace(SEQUENCE_WHOLE if whole != "off" else SequenceConfig(), length=length)
