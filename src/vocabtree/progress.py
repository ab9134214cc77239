"""Progress bars: shown on a terminal (or when asked for), silent otherwise."""

from __future__ import annotations

import sys
from collections.abc import Iterable

from tqdm import tqdm


def progress(
    iterable: Iterable, total: int | None = None, desc: str = "", enabled: bool | None = None
) -> Iterable:
    """Wrap ``iterable`` in a tqdm bar on stderr; ``enabled=None`` means "if stderr is a terminal"."""
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return iterable
    return tqdm(iterable, total=total, desc=desc, leave=False, dynamic_ncols=True, file=sys.stderr)
