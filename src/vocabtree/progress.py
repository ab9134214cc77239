"""Progress bars: shown on a terminal (or when asked for), silent otherwise; and the notice that
numba is compiling the kernels (the first run on a machine)."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager

from numba.core import event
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


def say(line: str) -> None:
    """One line on stderr that clears the progress bars shown first and draws them again below
    it (a message printed over a bar would share its line)."""
    tqdm.write(line, file=sys.stderr)


class CompileNotice(event.Listener):
    """Says once, when numba first compiles a kernel (nothing for this machine in its disk cache
    yet: a new install or a new numba), that this is happening and roughly how long it takes."""

    def __init__(self, say: Callable[[str], None]) -> None:
        self.say = say
        self.said = False

    def on_start(self, data: object) -> None:
        if not self.said:
            self.said = True
            self.say("compiling vocabtree's numba kernels for this machine, once: the first run of a "
                     "command takes up to a minute longer (later runs load them from numba's cache)")

    def on_end(self, data: object) -> None:
        pass


@contextmanager
def notify_compiling(say: Callable[[str], None], enabled: bool = True) -> Iterator[None]:
    """A :class:`CompileNotice` listening to numba's compilations inside the block."""
    if not enabled:
        yield
        return
    notice = CompileNotice(say)
    event.register("numba:compile", notice)
    try:
        yield
    finally:
        event.unregister("numba:compile", notice)
