"""Helpers shared by the CLI commands (printing tables, reading inputs under one policy)."""

from __future__ import annotations

import sys
import warnings
from collections.abc import Iterable, Iterator, Sequence

from cordriver.errors import DataQualityWarning
from cordriver.scene import Scene
from cordriver.sources import ReadResult, expand_inputs, load_ref


def read_results(inputs: Iterable, *, strict: bool = False) -> Iterator[ReadResult]:
    """:func:`cordriver.sources.read_inputs`, with quirk warnings kept in ``Scene.warnings``."""
    for ref in expand_inputs(list(inputs)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DataQualityWarning)
            result = load_ref(ref, strict=strict)
        yield result


def read_scenes(inputs: Iterable) -> list[Scene]:
    """Scenes of all inputs; the first unreadable one raises ``SourceReadError``."""
    return [r.scene for r in read_results(inputs, strict=True)]


def read_scenes_skipping(inputs: Iterable, *, strict: bool = False) -> tuple[list[Scene], list[ReadResult]]:
    """The bad-input policy of the commands that use scenes (``eval``, ``train``, ...).

    Unreadable inputs are skipped, each with a ``warning: skipped INPUT: REASON`` line on
    stderr, and returned so that the command can count them in its summary; with
    ``strict`` the first one raises ``SourceReadError`` (``--strict``).

    Returns:
        ``(scenes, failed)``: the scenes read, and a failed :class:`ReadResult` per skipped input.
    """
    scenes, failed = [], []
    for r in read_results(inputs, strict=strict):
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
