"""The inputs of every command that reads scenes, and one policy for inputs that cannot be read.

An input is a scene file (or scene folder) of one of the file sources of
:data:`cordriver.sources.registry.SOURCES` (ScenarioNet ``*.pkl``, Waymo ``Scenario`` TFRecords,
Waymo JSON, Argoverse 2 logs and scenarios, CommonRoad XML), a folder of them (searched recursively), a glob,
``synthetic:N[:SEED]``, ``synthetic-reactive:N[:SEED]`` (the reactive family), an in-memory :class:`~cordriver.scene.Scene`, or a :class:`SceneRef`.
Each file's source is detected from its name and its first bytes (:func:`detect_source`), or
named with ``source=`` (the commands' ``--source NAME``).
:func:`expand_inputs` turns inputs into one :class:`SceneRef` per scene without reading any
scene (detection reads a file's first bytes; a TFRecord's record headers are read to count its
scenes); a ref is small, picklable and loads its scene wherever it is sent (a worker process,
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
from cordriver.sources.registry import (
    DATAROOT,
    SOURCES,
    Source,
    call,
    check_source,
    file_sources,
    find_source,
    missing_extra,
)

if TYPE_CHECKING:
    from cordriver.sources.synthetic import SyntheticConfig
    from cordriver.sources.synthetic_reactive import ReactiveConfig

logger = logging.getLogger(__name__)

SYNTHETIC_PREFIX = "synthetic"
REACTIVE_PREFIX = "synthetic-reactive"


def detect_source(path: str | os.PathLike) -> Source | None:
    """The file source of one file: the first whose name pattern matches and whose sniff accepts
    it, else the first whose sniff accepts it whatever its name, else the first whose pattern
    matches (its reader then says what is wrong); ``None`` when nothing fits."""
    path = Path(path)
    sources = file_sources()
    named = [s for s in sources if s.matches_name(path.name)]
    for src in named:
        if src.sniffs(path):
            return src
    for src in sources:
        if src not in named and src.sniff is not None and src.sniffs(path):
            return src
    return named[0] if named else None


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
class SourceFile:
    """One scene of source ``source`` (a :data:`~cordriver.sources.registry.SOURCES` name) at
    ``path``: a file, a scene folder, or record ``index`` of a multi-scene file. ``key`` is the
    resolved path, with ``#index`` for a record of a multi-scene file (an input of that form
    reads that record again)."""

    path: str
    source: str
    index: int | None = None

    @property
    def key(self) -> str:
        base = str(Path(self.path).resolve())
        return base if self.index is None else f"{base}#{self.index}"

    def load(self) -> Scene:
        src = find_source(self.source)
        reason = missing_extra(src)
        if reason is not None:  # one line naming the file and the extra, before any reading
            raise SourceReadError(self.path, reason)
        return src.read(self.path, self.index)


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
class ReactiveSeed:
    """One generated reactive scene; ``key`` is ``scene:synthetic-reactive-{kind}-NNNNN``."""

    seed: int
    config: ReactiveConfig | None = None  # None: REACTIVE_DEFAULT

    @property
    def key(self) -> str:
        from cordriver.sources.synthetic_reactive import REACTIVE_DEFAULT, reactive_scene_id

        return f"scene:{reactive_scene_id(self.seed, self.config or REACTIVE_DEFAULT)}"

    def load(self) -> Scene:
        from cordriver.sources.synthetic_reactive import REACTIVE_DEFAULT, generate_reactive_scene

        return generate_reactive_scene(self.seed, self.config or REACTIVE_DEFAULT)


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


def parse_synthetic(spec: str, prefix: str = SYNTHETIC_PREFIX) -> tuple[int, int]:
    """``synthetic:N[:SEED]`` -> ``(N, SEED)`` (``synthetic`` alone is 4 scenes from seed 0).

    ``prefix`` is the family: ``synthetic`` or ``synthetic-reactive``.

    Raises:
        InputError: not of that form, or ``N < 1``.
    """
    parts = spec.split(":")
    try:
        if parts[0] != prefix or len(parts) > 3:
            raise ValueError
        num = int(parts[1]) if len(parts) > 1 and parts[1] else 4
        seed = int(parts[2]) if len(parts) > 2 else 0
    except ValueError:
        raise InputError(f"bad synthetic input {spec!r}: expected {prefix}:N or {prefix}:N:SEED") from None
    if num < 1 or seed < 0:
        raise InputError(f"bad synthetic input {spec!r}: N must be >= 1 and SEED >= 0")
    return num, seed


def _is_synthetic(text: str, prefix: str = SYNTHETIC_PREFIX) -> bool:
    return text == prefix or text.startswith(prefix + ":")


def file_refs(path: str | os.PathLike, src: Source | None) -> list[SceneRef]:
    """The refs of one file (or scene folder) read as source ``src`` (``None``: the ScenarioNet
    reader, whose error then says why the file is no scenario); a multi-scene file gives one
    ref per record."""
    text = os.fspath(path)
    if src is None or src.name == "scenarionet":
        return [ScenarioNetFile(text)]
    if src.records is None:
        return [SourceFile(src.path_of(text), src.name)]
    try:
        count = int(call(src.records, Path(text)))
    except SourceReadError as exc:
        return [UnreadableInput(text, exc.reason)]
    if count == 0:
        return [UnreadableInput(text, f"no records in this {src.name} file")]
    return [SourceFile(text, src.name, i) for i in range(count)]


def _dataroot_of(folder: Path) -> Source | None:
    """The dataset-root source (nuScenes) whose root ``folder`` is, or None."""
    return next((s for s in SOURCES.values() if s.kind == DATAROOT and s.sniffs_folder(folder)), None)


def _folder_refs(folder: Path, forced: Source | None) -> list[SceneRef]:
    """Scene refs of every file or scene folder under ``folder`` of a file source (``forced``
    only, when given), sorted by path; a dataset root under it is one unreadable input saying
    how to read it."""
    sources = [forced] if forced else list(file_sources())
    found: dict[str, list[SceneRef]] = {}
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        here = Path(root)
        scene_dir = next((s for s in sources if s.sniffs_folder(here)), None)
        if scene_dir is not None:
            dirs.clear()
            found[str(here)] = [SourceFile(str(here), scene_dir.name)]
            continue
        if forced is None and (root_src := _dataroot_of(here)) is not None:
            dirs.clear()
            found[str(here)] = [UnreadableInput(str(here), _dataroot_reason(root_src))]
            continue
        for name in files:
            if name in _index_files():
                continue
            p = here / name
            src = next((s for s in sources if s.matches_name(name) and s.sniffs(p)), None)
            if src is not None:
                found[str(p)] = file_refs(p, src)
    return [ref for _, refs in sorted(found.items()) for ref in refs]


def _dataroot_reason(src: Source) -> str:
    return f"a {src.name} dataset root, not scene files: read it with --source {src.name} --dataroot DIR"


def _record_input(text: str) -> SourceFile | None:
    """``FILE#N`` (the key of a record of a multi-scene file) as a ref, when FILE exists."""
    base, sep, index = text.rpartition("#")
    if not sep or not index.isdigit() or not Path(base).is_file():
        return None
    src = detect_source(base)
    if src is None or src.records is None:
        return None
    return SourceFile(base, src.name, int(index))


def _path_refs(text: str, forced: Source | None) -> list[SceneRef]:
    """The refs of an existing file or folder (a scene folder, or a folder searched recursively)."""
    path = Path(text)
    if path.is_file():
        return file_refs(text, forced or detect_source(path))
    if forced is not None:
        if forced.sniffs_folder(path):
            return [SourceFile(text, forced.name)]
    else:
        if (src := next((s for s in file_sources() if s.sniffs_folder(path)), None)) is not None:
            return [SourceFile(text, src.name)]
        if (root_src := _dataroot_of(path)) is not None:
            return [UnreadableInput(text, _dataroot_reason(root_src))]
    found = _folder_refs(path, forced)
    if found:
        return found
    patterns = ", ".join(p for s in ([forced] if forced else file_sources()) for p in s.patterns)
    what = (
        f"no {forced.name} scene files ({patterns})"
        if forced
        else f"no scenario .pkl files nor other scene files ({patterns})"
    )
    return [UnreadableInput(text, f"directory contains {what}")]


def expand_inputs(
    inputs: str | os.PathLike | Scene | SceneRef | Iterable, *, source: str | None = None
) -> list[SceneRef]:
    """One :class:`SceneRef` per scene named by ``inputs``, in order; no scene is read.

    Files stay as given (a missing one too: reading it reports "file not found"), their source
    detected by :func:`detect_source` (a multi-scene file, a TFRecord, gives one ref per
    record, counted from its framing); a scene folder (an AV2 sensor log) is one ref; other
    folders are searched recursively for the files and scene folders of every file source
    (ScenarioNet ``*.pkl`` but its index files, Waymo ``*.tfrecord*``, ``*.json``, AV2 and
    CommonRoad files whose first bytes fit); a nuScenes dataroot is an unreadable input saying
    to use ``--source nuscenes --dataroot``; globs are expanded (files and folders); ``synthetic:N[:SEED]`` gives
    ``N`` seeds (``synthetic-reactive:N[:SEED]`` of the reactive family). ``source`` names the source of every file and folder input instead (the
    commands' ``--source NAME``; folders are then searched for that source only). An fsspec
    URL (``s3://bucket/scenes/``, ``gs://...``, ``file:///data/x.pkl``, ``memory://...``; the
    file system's package installed and configured as usual; ScenarioNet pickles only) is a
    file, a folder or a glob too, listed through fsspec (the
    only remote call here) and read through it in the worker. A folder without scenarios or a
    glob without matches becomes an :class:`UnreadableInput` (reported when read).

    Raises:
        InputError: a malformed ``synthetic:`` input (a usage error, not a data problem), or a
            ``source`` that is unknown, not a file source, or whose extra is missing
            (:func:`cordriver.sources.registry.check_source`).
    """
    from cordriver.sources.scenarionet import expand_url

    forced = check_source(source) if source else None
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
        if _is_synthetic(text, REACTIVE_PREFIX) and not Path(text).exists():
            num, seed = parse_synthetic(text, REACTIVE_PREFIX)
            refs.extend(ReactiveSeed(seed + i) for i in range(num))
            continue
        path = Path(text)
        if path.exists():
            refs.extend(_path_refs(text, forced))
            continue
        if (record := _record_input(text)) is not None:
            refs.append(record)
            continue
        if not glob.has_magic(text):  # reading it says "file not found"
            refs.extend(file_refs(text, forced or detect_source(path)))
            continue
        matches = sorted(glob.glob(text, recursive=True))
        matches = [m for m in matches if Path(m).exists() and Path(m).name not in _index_files()]
        if not matches:
            refs.append(UnreadableInput(text, "no such file, directory or glob match"))
            continue
        found = _glob_refs(matches, forced)
        refs.extend(
            found or [UnreadableInput(text, "no scene file or scene folder among the glob's matches")]
        )
    return refs


def _glob_refs(matches: list[str], forced: Source | None) -> list[SceneRef]:
    """The refs of a glob's matches: every file as if named, and the matching folders that are
    scenes (AV2 sensor logs); other folders and the files inside a matched scene folder are
    left out (a recursive glob matches them too)."""
    sources = [forced] if forced else list(file_sources())
    scene_dirs: dict[str, Source] = {}
    for m in matches:
        if Path(m).is_dir() and (src := next((s for s in sources if s.sniffs_folder(Path(m))), None)):
            scene_dirs[m] = src
    inside = tuple(Path(d) for d in scene_dirs)
    refs: list[SceneRef] = []
    for m in matches:
        if m in scene_dirs:
            refs.append(SourceFile(m, scene_dirs[m].name))
        elif Path(m).is_file() and not any(d in Path(m).parents for d in inside):
            refs.extend(file_refs(m, forced or detect_source(Path(m))))
    return refs


def _index_files() -> set[str]:
    from cordriver.sources.scenarionet import INDEX_FILES

    return INDEX_FILES


def read_inputs(
    inputs: str | os.PathLike | Scene | SceneRef | Iterable,
    *,
    strict: bool = False,
    source: str | None = None,
) -> Iterator[ReadResult]:
    """Load every input of :func:`expand_inputs` in turn: a :class:`ReadResult` per scene.

    A scene that cannot be read gives a result with its ``error`` (the reason from
    :class:`~cordriver.errors.SourceReadError`, or ``"unexpected <Type>: ..."`` for any other
    exception of the reader, also logged with its traceback) and reading goes on.

    Args:
        inputs: as for :func:`expand_inputs`.
        strict: raise at the first input that cannot be read instead.
        source: the format of every file input (see :func:`expand_inputs`); ``None``: detected.

    Raises:
        SourceReadError: with ``strict``, the first failure (the reader's own
            :class:`~cordriver.errors.CordriverError` is raised as it is).
        InputError: a malformed ``synthetic:`` input.
    """
    for ref in expand_inputs(inputs, source=source):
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
    "ReactiveSeed",
    "ReadResult",
    "ScenarioNetFile",
    "SceneRef",
    "SourceFile",
    "SyntheticSeed",
    "UnreadableInput",
    "detect_source",
    "expand_inputs",
    "file_refs",
    "load_ref",
    "parse_synthetic",
    "read_inputs",
]
