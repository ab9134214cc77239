"""How results are printed: one JSON object per line (``--json``) or aligned text, and the
messages around them (``-q`` keeps only results and errors, ``-v`` adds details), each on stderr
with the one prefix ``vocabtree: warning:`` or ``vocabtree: error:``."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass

from ..database import Hit


def plural(n: int, noun: str) -> str:
    """``1 image``, ``2 images``."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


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


@dataclass(frozen=True)
class Output:
    """Where a command's messages go, by verbosity."""

    quiet: bool = False
    verbose: bool = False
    #: with ``--json``, stdout holds JSON only: summaries go to stderr
    json: bool = False

    def info(self, message: str) -> None:
        """A summary line (not with ``-q``)."""
        if not self.quiet:
            print(message, file=sys.stderr if self.json else sys.stdout, flush=True)

    def detail(self, message: str) -> None:
        """A line only ``-v`` shows."""
        if self.verbose:
            self.info(message)

    def warning(self, message: object) -> None:
        """A warning on stderr (not with ``-q``)."""
        if not self.quiet:
            print(f"vocabtree: warning: {message}", file=sys.stderr, flush=True)

    def wrote(self, path: object, what: str = "") -> None:
        """The line every command that writes a file prints: its path (and what it holds)."""
        self.info(f"wrote {path}" + (f": {what}" if what else ""))
