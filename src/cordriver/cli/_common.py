"""Helpers shared by the CLI commands (printing tables, reading inputs quietly)."""

from __future__ import annotations

import sys
import warnings
from collections.abc import Iterable, Sequence

from cordriver.errors import DataQualityWarning
from cordriver.scene import Scene
from cordriver.sources import open_scenes


def read_scenes(inputs: Iterable[str]) -> list[Scene]:
    """Scenes of all inputs; quirk warnings are kept in ``Scene.warnings`` instead of stderr."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        return list(open_scenes(list(inputs)))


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
