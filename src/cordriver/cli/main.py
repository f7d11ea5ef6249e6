"""The cordriver command line: one sub-command per module in this package.

Exit status (docs/cli.md): 0 done, 1 bad input (a file that cannot be read, an output that
must not or cannot be written), 2 usage (options), 3 partial results (some inputs or scenes
failed; the others are written), 130 interrupted. An expected failure is one line on stderr
naming the file and the reason; -v adds the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import traceback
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
    from cordriver.cli._common import CommandParser, HelpFormatter

    parser = argparse.ArgumentParser(
        prog="cordriver", description=__doc__, formatter_class=HelpFormatter, allow_abbrev=False
    )
    parser.add_argument("--version", action="version", version=f"cordriver {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level; tracebacks")
    # every sub-command's parser (and theirs) is a CommandParser: one style for all (docs/cli.md)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=CommandParser)
    for name in COMMAND_MODULES:
        importlib.import_module(f"cordriver.cli.{name}").register(subparsers)
    return parser


# Loggers of libraries that print banners and tips at INFO (Lightning: "GPU available", "💡 Tip").
_CHATTY_LOGGERS = (
    "lightning",
    "lightning.pytorch",
    "lightning.fabric",
    "pytorch_lightning",
    "lightning_fabric",
)


def _configure_logging(verbose: bool) -> None:
    """INFO with -v, else WARNING. Lightning sets its own logger to INFO when it is imported
    (later, inside a command), so the level is also put on the root handlers, which every
    propagated record passes; Lightning's PossibleUserWarning hints are hidden without -v."""
    import warnings

    level = logging.INFO if verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(level)
    for handler in logging.getLogger().handlers:
        handler.setLevel(level)
    for name in _CHATTY_LOGGERS:
        logging.getLogger(name).setLevel(level)
    if not verbose:
        warnings.filterwarnings("ignore", module=r"(pytorch_)?lightning(_fabric)?(\.|$)")
        warnings.filterwarnings("ignore", message=r".*(does not have many workers|litmodels|LitLogger).*")


def _error_line(exc: BaseException) -> str:
    """One line for an expected failure: the file and the reason."""
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"error: {exc.filename}: {exc.strerror or exc}"
    return f"error: {exc}"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script: runs the command and maps failures to exit codes.

    ``CordriverError`` (bad input, unwritable output) and ``OSError`` are one line and exit 1;
    ``KeyboardInterrupt`` exits 130; any other exception is reported as an unexpected error in
    one line (exit 1) and, with ``-v``, with its traceback.
    """
    from cordriver.errors import CordriverError

    parser = build_parser()
    args = parser.parse_args(argv)
    _configure_logging(args.verbose)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (CordriverError, OSError) as exc:
        if args.verbose:
            traceback.print_exc()
        print(_error_line(exc), file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - the last line of defence: one line, traceback with -v
        if args.verbose:
            traceback.print_exc()
        print(
            f"error: unexpected {type(exc).__name__}: {exc} (a bug: rerun with -v for the traceback and report it)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
