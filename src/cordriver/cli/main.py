"""The ``cordriver`` command line: one sub-command per module in this package."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

# Each module defines ``register(subparsers)``, adding its command(s) with
# ``set_defaults(func=...)``; ``func(args) -> int`` is the exit code.
COMMAND_MODULES: tuple[str, ...] = (
    "demo",
    "info",
    "viz",
    "annotate",
    "export",
    "compare",
    "eval",
    "features",
)
COMMAND_MODULES += ("train", "predict")  # learning (issue 15)
COMMAND_MODULES += ("closedloop",)  # closed-loop log replay (issue 14)
COMMAND_MODULES += ("experiment",)  # the paper's tables (issue 11)
COMMAND_MODULES += ("report",)  # the static browsable page (issue 26)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every sub-command registered."""
    from cordriver import __version__

    parser = argparse.ArgumentParser(prog="cordriver", description=__doc__)
    parser.add_argument("--version", action="version", version=f"cordriver {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"cordriver.cli.{name}").register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
