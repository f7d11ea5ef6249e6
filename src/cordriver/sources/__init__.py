"""Data sources: each turns its input into :class:`~cordriver.scene.Scene` objects.

``open_scenes`` is the one front end the CLI uses. An input is a ScenarioNet file, folder or
glob, or ``synthetic:N`` (``N`` generated scenes, seeds 0..N-1) or ``synthetic:N:SEED``.

:mod:`cordriver.sources.traffic` holds the traffic models of the synthetic source (IDM, path
following, leader search) for other simulators.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Iterable, Iterator

from cordriver.errors import InputError
from cordriver.scene import Scene

# name -> "module:function"; modules are imported only when used (devkits are optional).
SOURCES: dict[str, str] = {
    "scenarionet": "cordriver.sources.scenarionet:iter_scenes",
    "synthetic": "cordriver.sources.synthetic:generate_scenes",
    "nuscenes": "cordriver.sources.nuscenes:iter_scenes",
}


def _loader(name: str):
    if name not in SOURCES:
        raise InputError(f"unknown source {name!r}; known: {', '.join(sorted(SOURCES))}")
    module, func = SOURCES[name].split(":")
    return getattr(importlib.import_module(module), func)


def parse_synthetic(spec: str) -> tuple[int, int]:
    """``synthetic:N[:SEED]`` -> ``(N, SEED)``."""
    parts = spec.split(":")
    try:
        num = int(parts[1]) if len(parts) > 1 and parts[1] else 4
        seed = int(parts[2]) if len(parts) > 2 else 0
    except ValueError:
        raise InputError(f"bad synthetic input {spec!r}: expected synthetic:N or synthetic:N:SEED") from None
    if num < 1:
        raise InputError(f"bad synthetic input {spec!r}: N must be >= 1")
    return num, seed


def open_scenes(inputs: str | os.PathLike | Iterable[str | os.PathLike]) -> Iterator[Scene]:
    """Yield the scenes of every input, in order (see the module docstring for the forms)."""
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    for item in inputs:
        text = str(item)
        if text.startswith("synthetic"):
            num, seed = parse_synthetic(text)
            yield from _loader("synthetic")(num, seed=seed)
        else:
            yield from _loader("scenarionet")(item)


__all__ = ["SOURCES", "open_scenes", "parse_synthetic"]
