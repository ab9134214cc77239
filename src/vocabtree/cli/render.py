"""How results are printed: one JSON object per line (``--json``) or aligned text, and the
messages around them (``-q`` keeps only results, errors and what makes the exit status non-zero,
``-v`` adds details), each on stderr
with the one prefix ``vocabtree: warning:`` or ``vocabtree: error:``."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from ..database import Hit, reranked
from ..progress import say


def plural(n: int, noun: str) -> str:
    """``1 image``, ``2 images``."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


#: The header row of :func:`hit_lines`' table.
HIT_HEADER = f"  {'rank':>4s}  {'score':>8s}  {'id':>7s}  path"
#: What a :func:`~vocabtree.database.reranked` reason says in the table.
RERANKED = {"inliers": "ranked above higher scores by its inliers",
            "consensus": "ranked above higher scores by its spatial consensus"}


def hit_lines(hits: Sequence[Hit], verify: bool) -> list[str]:
    """A query's results as a table: a header row, then rank, score, id, path (and the
    verification outcome, and why a hit ranks above a higher score) per result."""
    lines = [HIT_HEADER + ("  verification" if verify else "")]
    for rank, (h, why) in enumerate(zip(hits, reranked(hits), strict=True), 1):
        v = h.verification
        mark = "" if not verify else (
            "  (not verified)" if v is None else
            f"  {'verified' if v.verified else 'rejected'}: {v.inliers} inliers, {v.model or 'no model'}")
        note = f"  [{RERANKED[why]}]" if why else ""
        lines.append(f"  {rank:4d}  {h.score:8.4f}  {h.id:7d}  {h.path}{mark}{note}")
    return lines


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
            say(f"vocabtree: warning: {message}")

    def cause(self, message: object) -> None:
        """A warning that explains a non-zero exit status (a skipped input, no match): shown with
        ``-q`` too, so that a quiet run that fails still says why."""
        say(f"vocabtree: warning: {message}")

    def wrote(self, path: object, what: str = "") -> None:
        """The line every command that writes a file prints: its path (and what it holds)."""
        self.info(f"wrote {path}" + (f": {what}" if what else ""))
