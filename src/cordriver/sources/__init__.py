"""Data sources: each turns its input into :class:`~cordriver.scene.Scene` objects.

An input is a scene file (ScenarioNet ``*.pkl`` in any MetaDrive layout, Waymo ``Scenario``
TFRecords, Waymo JSON; :data:`~cordriver.sources.inputs.FILE_FORMATS` lists the formats and how
each is detected), a folder or glob of them, ``synthetic:N`` (``N`` generated scenes, seeds
0..N-1) or ``synthetic:N:SEED`` (``synthetic-reactive:N[:SEED]``: scenes where the ego
reacts to an event, :mod:`cordriver.sources.synthetic_reactive`), or an in-memory scene. :func:`read_inputs` is the one
front end of the commands: one :class:`ReadResult` per scene, the scene or why it could not
be read (:mod:`cordriver.sources.inputs` describes the bad-input policy); :func:`open_scenes`
yields the scenes and raises at the first unreadable input.

:mod:`cordriver.sources.traffic` holds the traffic models of the synthetic source (IDM, path
following, leader search) for other simulators.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Iterable, Iterator

from cordriver.errors import InputError
from cordriver.scene import Scene
from cordriver.sources.inputs import (
    FILE_FORMATS,
    FileFormat,
    InMemoryScene,
    ReactiveSeed,
    ReadResult,
    ScenarioNetFile,
    SceneRef,
    SourceFile,
    SyntheticSeed,
    UnreadableInput,
    detect_format,
    expand_inputs,
    load_ref,
    parse_synthetic,
    read_inputs,
)

# name -> "module:function"; modules are imported only when used (devkits are optional).
SOURCES: dict[str, str] = {
    "scenarionet": "cordriver.sources.scenarionet:iter_scenes",
    "synthetic": "cordriver.sources.synthetic:generate_scenes",
    "synthetic-reactive": "cordriver.sources.synthetic_reactive:generate_reactive_scenes",
    "nuscenes": "cordriver.sources.nuscenes:iter_scenes",
    "waymo": "cordriver.sources.waymo:iter_scenes",  # Scenario TFRecords (waymo extra)
    "waymo_json": "cordriver.sources.waymo_json:iter_scenes",  # nocturne / GPUDrive JSON
    "argoverse2": "cordriver.sources.argoverse2:iter_scenes",
    "commonroad": "cordriver.sources.commonroad:iter_scenes",
}


def get_source(name: str):
    """The loader function of source ``name`` (imported on first use)."""
    if name not in SOURCES:
        raise InputError(f"unknown source {name!r}; known: {', '.join(sorted(SOURCES))}")
    module, func = SOURCES[name].split(":")
    return getattr(importlib.import_module(module), func)


def open_scenes(inputs: str | os.PathLike | Iterable[str | os.PathLike]) -> Iterator[Scene]:
    """Yield the scenes of every input, in order; the first unreadable input raises.

    Raises:
        SourceReadError: an input that cannot be read (use :func:`read_inputs` to go on).
    """
    for result in read_inputs(inputs, strict=True):
        yield result.scene


__all__ = [
    "FILE_FORMATS",
    "SOURCES",
    "FileFormat",
    "InMemoryScene",
    "ReactiveSeed",
    "ReadResult",
    "ScenarioNetFile",
    "SceneRef",
    "SourceFile",
    "SyntheticSeed",
    "UnreadableInput",
    "detect_format",
    "expand_inputs",
    "get_source",
    "load_ref",
    "open_scenes",
    "parse_synthetic",
    "read_inputs",
]
