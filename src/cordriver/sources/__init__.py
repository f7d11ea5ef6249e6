"""Data sources: each turns its input into :class:`~cordriver.scene.Scene` objects.

:data:`~cordriver.sources.registry.SOURCES` is the one table of sources: each one's name, how
its inputs are detected, its reader, its loader and its extra. An input is a scene file or
folder of a file source (ScenarioNet ``*.pkl`` in any MetaDrive layout, Waymo ``Scenario``
TFRecords, Waymo JSON, Argoverse 2 sensor logs and scenarios, CommonRoad XML), a folder or glob of them, ``synthetic:N`` (``N`` generated scenes, seeds
0..N-1) or ``synthetic:N:SEED`` (``synthetic-reactive:N[:SEED]``: scenes where the ego
reacts to an event, :mod:`cordriver.sources.synthetic_reactive`), or an in-memory scene. :func:`read_inputs` is the one
front end of the commands: one :class:`ReadResult` per scene, the scene or why it could not
be read (:mod:`cordriver.sources.inputs` describes the bad-input policy); :func:`open_scenes`
yields the scenes and raises at the first unreadable input.

:mod:`cordriver.sources.traffic` holds the traffic models of the synthetic source (IDM, path
following, leader search) for other simulators.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator

from cordriver.scene import Scene
from cordriver.sources.inputs import (
    InMemoryScene,
    ReactiveSeed,
    ReadResult,
    ScenarioNetFile,
    SceneRef,
    SourceFile,
    SyntheticSeed,
    UnreadableInput,
    detect_source,
    expand_inputs,
    load_ref,
    parse_synthetic,
    read_inputs,
)
from cordriver.sources.registry import SOURCES, Source, find_source, loader


def get_source(name: str):
    """The loader function of source ``name``: ``loader(paths)`` yields its scenes (imported on
    first use).

    Raises:
        InputError: no such source.
    """
    return loader(name)


def open_scenes(
    inputs: str | os.PathLike | Iterable[str | os.PathLike], *, source: str | None = None
) -> Iterator[Scene]:
    """Yield the scenes of every input (read as ``source`` when given), in order; the first
    unreadable input raises.

    Raises:
        SourceReadError: an input that cannot be read (use :func:`read_inputs` to go on).
        InputError: ``source`` unknown, not a file source, or its extra missing.
    """
    for result in read_inputs(inputs, strict=True, source=source):
        yield result.scene


__all__ = [
    "SOURCES",
    "InMemoryScene",
    "ReactiveSeed",
    "ReadResult",
    "ScenarioNetFile",
    "SceneRef",
    "Source",
    "SourceFile",
    "SyntheticSeed",
    "UnreadableInput",
    "detect_source",
    "expand_inputs",
    "find_source",
    "get_source",
    "load_ref",
    "open_scenes",
    "parse_synthetic",
    "read_inputs",
]
