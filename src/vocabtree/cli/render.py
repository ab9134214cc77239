"""How results are printed: one JSON object per line (``--json``) or aligned text, and the one
prefix of every message on stderr."""

from __future__ import annotations

import json
import sys

import numpy as np

from ..database import Hit


def hit_json(h: Hit, verify: bool) -> dict:
    """A result as JSON; with verification also ``inliers``, ``verified`` and ``model`` (whose
    matrix maps query pixels to the result's; null when no model was fitted or tried)."""
    out = {"id": h.id, "path": h.path, "score": h.score}
    if verify:
        v = h.verification
        out.update({"inliers": 0 if v is None else v.inliers,
                    "verified": v is not None and v.verified,
                    "model": None if v is None or v.model is None else
                    {"type": v.model, "matrix": np.asarray(v.matrix).tolist()}})
    return out


def hit_line(rank: int, h: Hit, verify: bool) -> str:
    """A result as a text line: rank, score, id, path (and the verification outcome)."""
    v = h.verification
    mark = "" if not verify else (
        "  (not verified)" if v is None else
        f"  {'verified' if v.verified else 'rejected'}: {v.inliers} inliers, {v.model or 'no model'}")
    return f"  {rank:3d}  {h.score:8.4f}  {h.id:7d}  {h.path}{mark}"


def json_line(obj: dict) -> None:
    """One JSON object on one line of stdout, flushed (results stream as they come)."""
    print(json.dumps(obj), flush=True)


def error(message: object) -> None:
    print(f"vocabtree: error: {message}", file=sys.stderr)


def warning(message: object) -> None:
    print(f"vocabtree: warning: {message}", file=sys.stderr)
