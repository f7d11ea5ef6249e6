"""Helpers shared by the CLI commands (printing tables, reading inputs under one policy)."""

from __future__ import annotations

import sys
import warnings
from collections.abc import Iterable, Iterator, Sequence

from cordriver.errors import DataQualityWarning
from cordriver.scene import Scene
from cordriver.sources import ReadResult, expand_inputs, load_ref
from cordriver.sources.inputs import format_names

AUTO_SOURCE = "files"  # --source default: each input's format detected from its name and bytes


def add_source_argument(parser) -> None:
    """``--source NAME``: the format of every file and folder input (default: detected per file)."""
    parser.add_argument(
        "--source",
        choices=(AUTO_SOURCE, *format_names()),
        default=AUTO_SOURCE,
        help="format of the inputs (default files: detected from each file's name and first bytes)",
    )


def source_of(args) -> str | None:
    """The file format named by ``--source``, or None (detect; also for ``--source nuscenes``)."""
    source = getattr(args, "source", AUTO_SOURCE)
    return source if source in format_names() else None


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
