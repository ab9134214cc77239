"""The ``vocabtree`` command: one module per subcommand; this one assembles them and maps errors
to exit statuses."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import NoReturn

from .. import runtime
from ..errors import Error
from ..progress import notify_compiling, say
from ..versions import versions_line
from . import (
    add,
    add_whole,
    demo,
    evaluate,
    export_vocab,
    import_vocab,
    info,
    listing,
    loops,
    pairs,
    query,
    remove,
    serve,
    show,
    train,
    update_vocab,
)
from .render import Output, error

#: Subcommands, in the order ``--help`` lists them.
COMMANDS = (train, add, query, pairs, show, loops, listing, remove, info, serve, evaluate, demo,
            import_vocab, export_vocab, update_vocab, add_whole)
#: Exit status of each error code (others: 1). Parameter errors are usage errors, as argparse's.
EXIT_STATUS = {"parameter": 2}
#: Exit status when the reader of our output went away (``| head``): 128 + SIGPIPE, silently.
BROKEN_PIPE = 141


class _Lowercase(logging.Formatter):
    """``vocabtree: warning: ...``, the prefix of every other message too."""

    def format(self, record: logging.LogRecord) -> str:
        record.levelname = record.levelname.lower()
        return super().format(record)


class Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (``vocabtree: error: train: argument --seed: ...``),
    exit status 2, as every other refused argument."""

    def error(self, message: str) -> NoReturn:
        command = self.prog.partition(" ")[2]
        where = f"{command}: " if command else ""
        self.exit(2, f"vocabtree: error: {where}{message} (see '{self.prog} --help')\n")

    def parse_known_args(self, args=None, namespace=None):
        """As argparse's, and arguments given after options (``add DB --vocab V IMG``) join the
        command's list of inputs (argparse fills an optional list before the options come)."""
        ns, extras = super().parse_known_args(args, namespace)
        lists = [a for a in self._actions if not a.option_strings and a.nargs == "*"]
        if lists and extras:
            strays = [a for a in extras if not a.startswith("-")]
            extras = [a for a in extras if a.startswith("-")]
            setattr(ns, lists[-1].dest, [*(getattr(ns, lists[-1].dest) or []), *strays])
        return ns, extras

    def parse_args(self, args=None, namespace=None):
        """As argparse's, with what the command did not recognise named by the command's own
        usage (``see 'vocabtree add --help'``)."""
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            command = getattr(ns, "command", None)
            subs = [a for a in self._actions if isinstance(a, argparse._SubParsersAction)]
            owner = subs[0].choices.get(command, self) if subs and command else self
            owner.error(f"unrecognized arguments: {' '.join(extras)}")
        return ns


#: The options every command takes (``_verbosity``), described once in docs/cli.md.
COMMON_FLAGS = frozenset({"-q", "--quiet", "-v", "--verbose", "--progress", "--no-progress"})


def _verbosity(p: argparse.ArgumentParser, default: object) -> None:
    p.add_argument("-q", "--quiet", action="store_true", default=default,
                   help="print only results and errors (default: off)")
    p.add_argument("-v", "--verbose", action="store_true", default=default,
                   help="also print details: log lines, each duplicate (default: off)")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=default,
                   help="show progress bars (default: when stderr is a terminal)")


def _note(message: str) -> None:
    say(f"vocabtree: note: {message}")


class _BarSafe(logging.Handler):
    """Log lines through :func:`~vocabtree.progress.say`, on their own line beside progress bars."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            say(self.format(record))
        except Exception:  # logging's own contract: a handler never raises
            self.handleError(record)


def parser() -> argparse.ArgumentParser:
    """The whole command line; ``-q``, ``-v`` and ``--progress`` go before or after the command."""
    p = Parser(
        prog="vocabtree",
        description="Image retrieval and place recognition with a vocabulary tree.",
        epilog="IMAGES are files, directories (searched recursively for image files) or @listfiles "
               "(one path per line).",
    )
    p.add_argument("--version", action="version", version=versions_line(),
                   help="print vocabtree's version and those of Python, NumPy, OpenCV and numba")
    _verbosity(p, None)
    common = Parser(add_help=False)
    _verbosity(common, argparse.SUPPRESS)  # given after the command, they win; absent, they keep
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", help="what to do")
    for command in COMMANDS:
        command.register(sub, common)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``vocabtree`` console script; returns the exit status."""
    runtime.from_environment()
    args = parser().parse_args(argv)
    args.out = Output(quiet=bool(args.quiet), verbose=bool(args.verbose),
                      json=bool(getattr(args, "json", False)))
    if args.quiet:
        args.progress = False
    handler = _BarSafe()
    handler.setFormatter(_Lowercase("vocabtree: %(levelname)s: %(message)s"))
    level = logging.ERROR if args.quiet else logging.INFO if args.verbose else logging.WARNING
    logging.basicConfig(level=level, handlers=[handler], force=True)  # the command owns its output
    # Dask's start and stop lines are noise in a command's output (its warnings stay)
    logging.getLogger("distributed").setLevel(max(level, logging.WARNING))
    try:
        with notify_compiling(_note, not args.quiet and sys.stderr.isatty()):
            return args.run(args)
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return BROKEN_PIPE
    except Error as e:
        error(e)
        return EXIT_STATUS.get(e.code, 1)
    except OSError as e:
        error(f"{e.filename if e.filename is not None else args.command}: {e.strerror or e}")
    except KeyboardInterrupt:
        print("vocabtree: interrupted", file=sys.stderr)
        return 130
    return 1
