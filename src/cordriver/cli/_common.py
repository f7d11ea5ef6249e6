"""Helpers shared by the CLI commands: the parser style, the common options, printing tables,
reading inputs under one policy."""

from __future__ import annotations

import argparse
import re
import sys
import warnings
from collections.abc import Iterable, Iterator, Sequence

from cordriver.errors import DataQualityWarning
from cordriver.scene import Scene
from cordriver.sources import ReadResult, expand_inputs, load_ref
from cordriver.sources.registry import DATAROOT, FILES, check_source, source_names

AUTO_SOURCE = "files"  # --source default: each input's source detected from its name and bytes


def source_help(*, dataroot: bool = False) -> str:
    """The help of ``--source``: the names it takes (file sources; ``nuscenes`` with ``dataroot``)."""
    names = source_names(FILES, DATAROOT) if dataroot else source_names(FILES)
    return (
        f"source of every INPUT: {AUTO_SOURCE} (detected from each file's or folder's name and first bytes) "
        f"or one of {', '.join(names)}"
    )


def add_source_argument(parser, *, dataroot: bool = False) -> None:
    """``--source NAME``: the source of every file and folder input (default: detected per input);
    with ``dataroot`` also ``--source nuscenes --dataroot DIR ...`` (the nuScenes options), whose
    scenes :func:`data_inputs` gives as refs.

    Any name is accepted here and checked by :func:`source_of`, so that a wrong name or a
    missing extra is one line naming it (not argparse's usage text)."""
    if dataroot:
        from cordriver.cli._nuscenes import add_nuscenes_arguments

        add_nuscenes_arguments(parser)
        parser.set_defaults(_dataroot_refs=True)
        return
    parser.add_argument("--source", default=AUTO_SOURCE, metavar="NAME", help=source_help())


def source_of(args) -> str | None:
    """The file source named by ``--source``, or None (detect; also for ``--source nuscenes``,
    read by :func:`cordriver.cli._nuscenes.nuscenes_scenes_from_args`).

    Raises:
        InputError: an unknown name, a source not read from files, or its extra missing (one line).
    """
    source = getattr(args, "source", AUTO_SOURCE)
    if source == AUTO_SOURCE or (source == "nuscenes" and hasattr(args, "dataroot")):
        return None  # detected; or the dataroot options of this command read it
    check_source(source)
    return source


def with_source(inputs: Iterable, source: str | None) -> list:
    """``inputs`` as they are (``source`` None), or as scene refs read as format ``source``."""
    return list(inputs) if source is None else expand_inputs(list(inputs), source=source)


def read_results(
    inputs: Iterable, *, strict: bool = False, source: str | None = None
) -> Iterator[ReadResult]:
    """:func:`cordriver.sources.read_inputs`, with quirk warnings kept in ``Scene.warnings``."""
    for ref in expand_inputs(list(inputs), source=source):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DataQualityWarning)
            result = load_ref(ref, strict=strict)
        yield result


def read_scenes(inputs: Iterable, source: str | None = None) -> list[Scene]:
    """Scenes of all inputs; the first unreadable one raises ``SourceReadError``."""
    return [r.scene for r in read_results(inputs, strict=True, source=source)]


def read_scenes_skipping(
    inputs: Iterable, *, strict: bool = False, source: str | None = None
) -> tuple[list[Scene], list[ReadResult]]:
    """The bad-input policy of the commands that use scenes (``eval``, ``train``, ...).

    Unreadable inputs are skipped, each with a ``warning: skipped INPUT: REASON`` line on
    stderr, and returned so that the command can count them in its summary; with
    ``strict`` the first one raises ``SourceReadError`` (``--strict``).

    Returns:
        ``(scenes, failed)``: the scenes read, and a failed :class:`ReadResult` per skipped input.
    """
    scenes, failed = [], []
    for r in read_results(inputs, strict=strict, source=source):
        if r.ok:
            scenes.append(r.scene)
        else:
            failed.append(r)
            err(f"warning: skipped {r.key}: {r.error}")
    return scenes, failed


_ROLE = re.compile(r":[a-z]+:`(~?)([^`]+)`")
_EMPHASIS = re.compile(r"(?<![*\w])\*([^*\s][^*]*?)\*(?![*\w])")


def plain_text(text: str | None) -> str | None:
    """Help text without reStructuredText markup (double backquotes, roles such as
    :func:`name`, single-star emphasis)."""
    if text is None:
        return None
    text = _ROLE.sub(lambda m: m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2), text)
    return _EMPHASIS.sub(r"\1", text.replace("``", ""))


_SAYS_DEFAULT = re.compile(r"\(default\b|%\(default\)|\bdefault:", re.IGNORECASE)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions as written (plain text, paragraphs kept) and every option's default shown
    (``argparse.ArgumentDefaultsHelpFormatter``'s rule, without the empty ones: None, False, [])."""

    def _get_help_string(self, action) -> str:
        text = action.help or ""
        if _SAYS_DEFAULT.search(text):
            return text
        default = action.default
        if default in (None, False, argparse.SUPPRESS) or default == [] or default == ():
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return f"{text} (default: %(default)s)" if text else "default: %(default)s"
        return text


class CommandParser(argparse.ArgumentParser):
    """The parser of every sub-command (and of theirs): no prefix matching (``--data`` is never
    taken for ``--dataroot``), defaults in the help, plain-text help, and ``-v`` accepted after
    the command as well as before it."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("allow_abbrev", False)
        kwargs.setdefault("formatter_class", HelpFormatter)
        kwargs["description"] = plain_text(kwargs.get("description"))
        super().__init__(*args, **kwargs)
        self.add_argument(
            "-v",
            "--verbose",
            action="store_true",
            default=argparse.SUPPRESS,
            help="log at INFO level; tracebacks",
        )

    def add_argument(self, *args, **kwargs):
        if isinstance(kwargs.get("help"), str):
            kwargs["help"] = plain_text(kwargs["help"])
        return super().add_argument(*args, **kwargs)


DATA_HELP = (
    "scene files or folders of any source (ScenarioNet, Waymo, AV2, CommonRoad; detected) or globs; "
    "synthetic:N[:SEED]"
)
THREADS_DEFAULT = 1


def add_data_arguments(
    parser, *, required: bool = True, positional: bool = False, help: str = DATA_HELP, default=None
) -> None:
    """``--data INPUT...``; with ``positional`` the inputs are also accepted as positionals (the
    older spelling of annotate, info, viz: ``cordriver info X`` is ``cordriver info --data X``).
    :func:`data_inputs` merges both."""
    if positional:
        parser.add_argument("inputs", nargs="*", metavar="INPUT", help=f"{help} (the same as --data)")
    parser.add_argument("--data", nargs="+", default=None, metavar="INPUT", help=help)
    parser.set_defaults(_data_required=required, _data_default=default)


def data_inputs(args) -> list:
    """The inputs given as positionals and with ``--data`` (positionals first); with
    ``--source nuscenes --dataroot DIR`` (commands of :func:`add_source_argument` with
    ``dataroot``) a scene ref per scene of the dataroot's split instead.

    Raises:
        InputError: none given to a command that needs them.
    """
    from cordriver.errors import InputError

    if getattr(args, "_dataroot_refs", False) and getattr(args, "source", None) == "nuscenes":
        from cordriver.cli._nuscenes import nuscenes_refs_from_args

        return nuscenes_refs_from_args(args)
    inputs = list(getattr(args, "inputs", None) or []) + list(getattr(args, "data", None) or [])
    if not inputs and getattr(args, "_data_default", None):
        inputs = list(args._data_default)
    if not inputs and getattr(args, "_data_required", False):
        raise InputError("give the data with --data INPUT... (files, folders, globs, synthetic:N)")
    return inputs


def add_threads_argument(parser) -> None:
    """``--threads N``: torch CPU threads of this process (one documented default for every command)."""
    parser.add_argument(
        "--threads",
        type=int,
        default=THREADS_DEFAULT,
        help="torch CPU threads of this process (0: torch's default, one per core; 1 suits a shared "
        "machine and worker processes; no effect where no network runs)",
    )


def apply_threads(args, uses_torch: bool = True) -> None:
    """Set torch's thread count from ``--threads`` (0 leaves torch's default). A command that
    does not use torch passes ``uses_torch=False``: torch is then not imported for it."""
    n = getattr(args, "threads", 0)
    if n and (uses_torch or "torch" in sys.modules):
        import torch

        torch.set_num_threads(n)


def add_workers_argument(parser, help: str | None = None) -> None:
    """``--workers/-j N``: worker processes."""
    parser.add_argument(
        "--workers",
        "-j",
        type=int,
        default=None,
        help=help
        or "worker processes (default 1; with --executor ray: CPUs of the Ray instance started here, default all)",
    )


def add_quiet_argument(parser) -> None:
    """``--quiet/-q``: no progress bars."""
    parser.add_argument("--quiet", "-q", action="store_true", help="no progress bars")


def add_overwrite_argument(parser, what: str = "OUTPUT") -> None:
    """``--overwrite``: replace an existing output (never an input; docs/cli.md)."""
    parser.add_argument(
        "--overwrite", action="store_true", help=f"replace an existing {what}; an input is never replaced"
    )


def add_strict_argument(parser) -> None:
    """``--strict``: stop at the first unreadable input (default: skip it with a warning)."""
    parser.add_argument(
        "--strict",
        action="store_true",
        help="stop at the first unreadable input (default: skip it with a warning and count it)",
    )


def format_table(
    header: Sequence[str], rows: Sequence[Sequence[object]], align_left: int = 1, last_left: bool = False
) -> str:
    """A plain-text table; the first ``align_left`` columns (and the last, if asked) are left-aligned."""
    cells = [[str(c) for c in header]] + [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]

    def fmt(row):
        return "  ".join(
            c.ljust(w) if i < align_left or (last_left and i == len(widths) - 1) else c.rjust(w)
            for i, (c, w) in enumerate(zip(row, widths, strict=True))
        )

    lines = [fmt(cells[0]), "  ".join("-" * w for w in widths)]
    lines += [fmt(r) for r in cells[1:]]
    return "\n".join(lines)


def err(message: str) -> None:
    """A message to stderr."""
    print(message, file=sys.stderr)


def report_error(exc: BaseException) -> None:
    """An expected failure as one line ``error: FILE: REASON`` on stderr; with ``-v`` (logging at
    INFO, set by ``cordriver.cli.main``) the traceback first. Call it inside the ``except`` block."""
    import logging
    import traceback

    if logging.getLogger().isEnabledFor(logging.INFO):
        traceback.print_exc()
    err(f"error: {exc}")
