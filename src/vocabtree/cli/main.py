"""The ``vocabtree`` command: one module per subcommand; this one assembles them and maps errors
to exit statuses."""

from __future__ import annotations

import argparse
import logging
import sys

from .. import __version__
from ..errors import Error
from . import add, demo, evaluate, info, loops, query, remove, show, train
from .render import error

#: Subcommands, in the order ``--help`` lists them.
COMMANDS = (train, add, query, show, loops, remove, info, evaluate, demo)
#: Exit status of each error code (others: 1). Parameter errors are usage errors, as argparse's.
EXIT_STATUS = {"parameter": 2}


def parser() -> argparse.ArgumentParser:
    """The whole command line."""
    p = argparse.ArgumentParser(
        prog="vocabtree",
        description="Image retrieval and place recognition with a vocabulary tree.",
        epilog="IMAGES are files, directories (searched recursively for image files) or @listfiles "
               "(one path per line).",
    )
    p.add_argument("--version", action="version", version=f"vocabtree {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="show progress bars (default: when stderr is a terminal)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        command.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``vocabtree`` console script; returns the exit status."""
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="vocabtree: %(levelname)s: %(message)s", stream=sys.stderr)
    try:
        return args.run(args)
    except Error as e:
        error(e)
        return EXIT_STATUS.get(e.code, 1)
    except OSError as e:
        error(f"{e.filename if e.filename is not None else args.command}: {e.strerror or e}")
    except KeyboardInterrupt:
        print("vocabtree: interrupted", file=sys.stderr)
        return 130
    return 1
