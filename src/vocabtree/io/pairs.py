"""Image pairs for structure from motion: every image's most similar other images, as the pair
lists hloc (``pairs_from_retrieval``) and COLMAP (``matches_importer --match_type pairs``) read:
``name_a name_b`` per line, names as the database holds them.

Each image queries the database through the one search pipeline, entered with what the database
stores of it (its keypoints, descriptors or a compact store's match codes, word ids and
signatures; no image is read), so that its neighbours rank as ``query`` ranks them: the
embedding, verification, re-ranking and expansion stages included, the image itself left out.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from ..config import PairsConfig, updated
from ..database import Index
from ..errors import ParameterError
from ..features import Features
from ..progress import progress
from ..search import Query
from ..verify import Verification


def stored_query(db: Index, image_id: int) -> Query:
    """An image of ``db`` as a query of it, from what the database stores: its keypoints with
    their descriptors (a compact store's match codes, which verification takes in their place),
    word ids and signatures; the image itself excluded from the results."""
    kp = db.keypoints(image_id)
    row = db.entry(image_id)
    desc = kp["desc"] if "desc" in kp else kp["code"]
    feats = Features(kp["xy"], kp["size"], kp["angle"], desc, row["width"], row["height"])
    sig = db.signatures([image_id])[0] if db.vocabulary.embedding is not None else None
    return Query(feats, kp["words"], sig, frozenset({image_id}))


def _neighbours(db: Index, image_id: int, config: PairsConfig) -> list[tuple[int, Verification | None]]:
    """``image_id``'s best ``top`` other images, best first, each with its verification (None
    without ``--verify``)."""
    hits = db.query(stored_query(db, image_id), replace(config.query, top=config.top))
    return [(h.id, h.verification) for h in hits]


def pair_results(db: Index, config: PairsConfig | None = None, *, show_progress: bool | None = None,
                 **changes) -> Iterator[tuple[int, int, Verification | None]]:
    """``(id_a, id_b, verification)`` of every image ``a`` and its ``top`` neighbours
    (:class:`PairsConfig`): never a self pair; directed, one per image and neighbour in rank
    order; otherwise each unordered pair once, where it first appears."""
    config = updated(config, PairsConfig, changes)
    seen: set[tuple[int, int]] = set()
    for r in progress(db.rows(), total=len(db), desc="pairs", enabled=show_progress):
        for other, result in _neighbours(db, r["id"], config):
            if not config.directed:
                key = (min(r["id"], other), max(r["id"], other))
                if key in seen:
                    continue
                seen.add(key)
            yield r["id"], other, result


def image_pairs(db: Index, config: PairsConfig | None = None, *, show_progress: bool | None = None,
                **changes) -> Iterator[tuple[str, str]]:
    """``(name_a, name_b)`` of the pairs of :func:`pair_results`."""
    names = {r["id"]: r["path"] for r in db.rows()}
    spaced = next((n for n in names.values() if len(n.split()) != 1), None)
    if spaced is not None:
        raise ParameterError(f"image name {spaced!r} holds white space, which a pair list cannot hold")
    for a, b, _ in pair_results(db, config, show_progress=show_progress, **changes):
        yield names[a], names[b]


def write_pairs(pairs: Iterator[tuple[str, str]], path: str | os.PathLike) -> int:
    """Write pairs as ``name_a name_b`` lines; the file appears whole or not at all. Returns the
    number of lines."""
    lines = [f"{a} {b}\n" for a, b in pairs]
    dest = Path(path)
    tmp = dest.with_name(f".{dest.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text("".join(lines))
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    return len(lines)
