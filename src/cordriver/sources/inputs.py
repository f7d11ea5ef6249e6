"""The inputs of every command that reads scenes, and one policy for inputs that cannot be read.

An input is a ScenarioNet scenario file, a folder of them (searched for ``*.pkl``), a glob,
``synthetic:N[:SEED]``, an in-memory :class:`~cordriver.scene.Scene`, or a :class:`SceneRef`.
:func:`expand_inputs` turns inputs into one :class:`SceneRef` per scene without reading any
file; a ref is small, picklable and loads its scene wherever it is sent (a worker process,
a cluster node). :func:`read_inputs` loads refs one at a time and yields a
:class:`ReadResult` per scene: the scene, or why it could not be read.

The bad-input policy (README, "Commands"): an input that names nothing, a truncated or
foreign pickle, a file that is not a scenario, are each one failed :class:`ReadResult` with
the input and the reason; reading goes on with the next input. ``strict=True`` raises at the first failure instead. Commands list the failures
(``info``), or skip them with a warning and count them in their summary (``eval``,
``annotate`` and every later command).

Example:
    >>> from cordriver.sources.inputs import read_inputs
    >>> for r in read_inputs(["scenes/", "synthetic:2"]):  # doctest: +SKIP
    ...     print(r.key, r.scene.num_keyframes if r.ok else r.error)
"""

from __future__ import annotations

import glob
import logging
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from cordriver._io import is_url
from cordriver.errors import CordriverError, InputError, SourceReadError
from cordriver.scene import Scene

if TYPE_CHECKING:
    from cordriver.sources.synthetic import SyntheticConfig

logger = logging.getLogger(__name__)

SYNTHETIC_PREFIX = "synthetic"


@runtime_checkable
class SceneRef(Protocol):
    """A reference to one scene that can be loaded anywhere (picklable, cheap to send).

    ``key`` identifies the input in outputs, summaries and resume records; it is known
    before the scene is loaded.
    """

    @property
    def key(self) -> str: ...

    def load(self) -> Scene:
        """The scene; raises :class:`~cordriver.errors.CordriverError` when it cannot be read."""
        ...


@dataclass(frozen=True)
class ScenarioNetFile:
    """A ScenarioNet scenario pickle; ``key`` is its resolved path (a URL stays as it is)."""

    path: str

    @property
    def key(self) -> str:
        return self.path if is_url(self.path) else str(Path(self.path).resolve())

    def load(self) -> Scene:
        from cordriver.sources.scenarionet import read_scenario

        return read_scenario(self.path)


@dataclass(frozen=True)
class SyntheticSeed:
    """One generated scene; ``key`` is ``scene:synthetic-NNNNN`` (like an in-memory scene's)."""

    seed: int
    config: SyntheticConfig | None = None  # None: SYNTHETIC_DEFAULT

    @property
    def key(self) -> str:
        from cordriver.sources.synthetic import scene_id_of

        return f"scene:{scene_id_of(self.seed)}"

    def load(self) -> Scene:
        from cordriver.sources.synthetic import SYNTHETIC_DEFAULT, generate_scene

        return generate_scene(self.seed, self.config or SYNTHETIC_DEFAULT)


@dataclass(frozen=True)
class InMemoryScene:
    """A scene already in memory (from any reader); ``key`` is ``scene:<scene_id>``."""

    scene: Scene

    @property
    def key(self) -> str:
        return f"scene:{self.scene.scene_id}"

    def load(self) -> Scene:
        return self.scene


@dataclass(frozen=True)
class UnreadableInput:
    """An input that names no scene (no such file, an empty folder, a glob without matches)."""

    text: str
    reason: str

    @property
    def key(self) -> str:
        return self.text

    def load(self) -> Scene:
        raise SourceReadError(self.text, self.reason)


@dataclass(frozen=True)
class ReadResult:
    """The outcome of reading one input: its ``scene``, or the ``error`` that stopped it.

    Attributes:
        key: the input (:attr:`SceneRef.key`).
        scene: the scene, ``None`` when it could not be read.
        error: why it could not be read (``""`` when ``scene`` is set).
    """

    key: str
    scene: Scene | None = None
    error: str = ""

    @property
    def ok(self) -> bool:
        return self.scene is not None


def parse_synthetic(spec: str) -> tuple[int, int]:
    """``synthetic:N[:SEED]`` -> ``(N, SEED)`` (``synthetic`` alone is 4 scenes from seed 0).

    Raises:
        InputError: not of that form, or ``N < 1``.
    """
    parts = spec.split(":")
    try:
        if parts[0] != SYNTHETIC_PREFIX or len(parts) > 3:
            raise ValueError
        num = int(parts[1]) if len(parts) > 1 and parts[1] else 4
        seed = int(parts[2]) if len(parts) > 2 else 0
    except ValueError:
        raise InputError(f"bad synthetic input {spec!r}: expected synthetic:N or synthetic:N:SEED") from None
    if num < 1 or seed < 0:
        raise InputError(f"bad synthetic input {spec!r}: N must be >= 1 and SEED >= 0")
    return num, seed


def _is_synthetic(text: str) -> bool:
    return text == SYNTHETIC_PREFIX or text.startswith(SYNTHETIC_PREFIX + ":")


def expand_inputs(inputs: str | os.PathLike | Scene | SceneRef | Iterable) -> list[SceneRef]:
    """One :class:`SceneRef` per scene named by ``inputs``, in order; no file is read.

    Files stay as given (a missing one too: reading it reports "file not found"), folders are
    searched recursively for scenario ``*.pkl`` (ScenarioNet index files excluded), globs are
    expanded; ``synthetic:N[:SEED]`` gives ``N`` seeds. An fsspec URL (``s3://bucket/scenes/``,
    ``gs://...``, ``file:///data/x.pkl``, ``memory://...``; the file system's package installed
    and configured as usual) is a file, a folder or a glob too, listed through fsspec (the
    only remote call here) and read through it in the worker. A folder without scenarios or a
    glob without matches becomes an :class:`UnreadableInput` (reported when read).

    Raises:
        InputError: a malformed ``synthetic:`` input (a usage error, not a data problem).
    """
    from cordriver.sources.scenarionet import expand_paths, expand_url

    if isinstance(inputs, (str, os.PathLike, Scene)) or isinstance(inputs, SceneRef):
        inputs = [inputs]
    refs: list[SceneRef] = []
    for item in inputs:
        if isinstance(item, Scene):
            refs.append(InMemoryScene(item))
            continue
        if isinstance(item, SceneRef):
            refs.append(item)
            continue
        text = os.fspath(item)
        if is_url(text):  # read through fsspec: s3://, gs://, file://, memory:// ...
            try:
                refs.extend(ScenarioNetFile(url) for url in expand_url(text))
            except SourceReadError as exc:
                refs.append(UnreadableInput(text, exc.reason))
            continue
        if _is_synthetic(text) and not Path(text).exists():
            num, seed = parse_synthetic(text)
            refs.extend(SyntheticSeed(seed + i) for i in range(num))
            continue
        path = Path(text)
        other = _other_format_refs(path)
        if other is not None:
            refs.extend(other)
            continue
        if path.is_file():
            refs.append(ScenarioNetFile(text))
            continue
        if not path.exists() and not glob.has_magic(text):  # reading it says "file not found"
            refs.append(ScenarioNetFile(text))
            continue
        try:
            refs.extend(ScenarioNetFile(str(p)) for p in expand_paths([text]))
        except SourceReadError as exc:
            refs.append(UnreadableInput(text, exc.reason))
    return refs


# Readers of other formats: "module:function" taking a path and returning its refs (empty when
# the path holds none of that format); imported only when a path is looked at.
_FORMAT_FINDERS = (
    "cordriver.sources.argoverse2:find_inputs",  # AV2 sensor log folders, scenario_*.parquet
    "cordriver.sources.commonroad:find_inputs",  # CommonRoad *.xml
)


def _other_format_refs(path: Path) -> list[SceneRef] | None:
    """The refs of a file or folder of another format than ScenarioNet, or None when it holds none.

    A folder holding scenes of such a format gives them all, with any ScenarioNet ``*.pkl``
    under it as well (a folder of mixed sources); a glob gives its matches' scenes.
    """
    import importlib

    if not path.exists():
        if not glob.has_magic(str(path)):
            return None
        matches = [Path(m) for m in sorted(glob.glob(str(path), recursive=True))]
        found = [r for m in matches if m.suffix != ".pkl" for r in (_other_format_refs(m) or [])]
        if not found:
            return None
        return found + [ScenarioNetFile(str(m)) for m in matches if m.suffix == ".pkl" and m.is_file()]
    if path.is_file() and path.suffix == ".pkl":
        return None
    refs: list[SceneRef] = []
    for spec in _FORMAT_FINDERS:
        module, func = spec.split(":")
        refs.extend(getattr(importlib.import_module(module), func)(path))
    if not refs:
        return None
    if path.is_dir():
        from cordriver.sources.scenarionet import expand_paths

        try:
            refs.extend(ScenarioNetFile(str(p)) for p in expand_paths([path]))
        except SourceReadError:
            pass
    return refs


def read_inputs(
    inputs: str | os.PathLike | Scene | SceneRef | Iterable, *, strict: bool = False
) -> Iterator[ReadResult]:
    """Load every input of :func:`expand_inputs` in turn: a :class:`ReadResult` per scene.

    A scene that cannot be read gives a result with its ``error`` (the reason from
    :class:`~cordriver.errors.SourceReadError`, or ``"unexpected <Type>: ..."`` for any other
    exception of the reader, also logged with its traceback) and reading goes on.

    Args:
        inputs: as for :func:`expand_inputs`.
        strict: raise at the first input that cannot be read instead.

    Raises:
        SourceReadError: with ``strict``, the first failure (the reader's own
            :class:`~cordriver.errors.CordriverError` is raised as it is).
        InputError: a malformed ``synthetic:`` input.
    """
    for ref in expand_inputs(inputs):
        yield load_ref(ref, strict=strict)


def load_ref(ref: SceneRef, *, strict: bool = False) -> ReadResult:
    """Load one ref under the bad-input policy of :func:`read_inputs`."""
    try:
        return ReadResult(ref.key, scene=ref.load())
    except SourceReadError as exc:
        if strict:
            raise
        return ReadResult(ref.key, error=exc.reason)
    except CordriverError as exc:
        if strict:
            raise
        return ReadResult(ref.key, error=f"{type(exc).__name__}: {exc}")
    except Exception as exc:  # noqa: BLE001 - a reader bug on one file must not end a long run
        logger.exception("reading %s failed", ref.key)
        reason = f"unexpected {type(exc).__name__}: {exc}"
        if strict:
            raise SourceReadError(ref.key, reason) from exc
        return ReadResult(ref.key, error=reason)


__all__ = [
    "InMemoryScene",
    "ReadResult",
    "ScenarioNetFile",
    "SceneRef",
    "SyntheticSeed",
    "UnreadableInput",
    "expand_inputs",
    "load_ref",
    "parse_synthetic",
    "read_inputs",
]
