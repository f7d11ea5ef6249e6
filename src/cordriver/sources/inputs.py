"""The inputs of every command that reads scenes, and one policy for inputs that cannot be read.

An input is a scene file of one of the :data:`FILE_FORMATS` (ScenarioNet ``*.pkl``, Waymo
``Scenario`` TFRecords, Waymo JSON, ...), a folder of them (searched recursively), a glob,
``synthetic:N[:SEED]``, ``synthetic-reactive:N[:SEED]`` (the reactive family), an in-memory :class:`~cordriver.scene.Scene`, or a :class:`SceneRef`.
Each file's format is detected from its name and its first bytes (:func:`detect_format`), or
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

import fnmatch
import glob
import importlib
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
    from cordriver.sources.synthetic_reactive import ReactiveConfig

logger = logging.getLogger(__name__)

SYNTHETIC_PREFIX = "synthetic"
REACTIVE_PREFIX = "synthetic-reactive"


@dataclass(frozen=True)
class FileFormat:
    """How the inputs find and read one file format (one entry of :data:`FILE_FORMATS`).

    Attributes:
        source: the format's name (a key of :data:`cordriver.sources.SOURCES`; ``--source NAME``).
        patterns: ``fnmatch`` patterns of the file names searched for in folders.
        reader: ``"module:function"`` reading one scene: ``function(path)``, or
            ``function(path, index)`` for a format with ``records``.
        sniff: ``"module:function"`` ``(path) -> bool``: whether the file (or, with ``folders``,
            the folder) holds this format, from a few bytes; ``None``: every matching name does.
        records: ``"module:function"`` ``(path) -> int``: the number of scenes in a file of a
            multi-scene format (read from its framing, not its payload); ``None``: one per file.
        folders: the format's scenes are folders (``sniff`` is asked about each folder searched).
    """

    source: str
    patterns: tuple[str, ...]
    reader: str
    sniff: str | None = None
    records: str | None = None
    folders: bool = False

    def matches_name(self, name: str) -> bool:
        return any(fnmatch.fnmatch(name, p) for p in self.patterns)


def _call(spec: str, *args):
    module, func = spec.split(":")
    return getattr(importlib.import_module(module), func)(*args)


# Detection order: the first format whose pattern matches a file's name and whose sniff accepts it.
# A helper adding a format adds one entry here and one in ``cordriver.sources.SOURCES``.
FILE_FORMATS: tuple[FileFormat, ...] = (
    FileFormat("scenarionet", ("*.pkl",), "cordriver.sources.scenarionet:read_scenario"),
    FileFormat(
        "waymo",
        ("*.tfrecord", "*.tfrecord-*", "*.tfrecords"),
        "cordriver.sources.waymo:read_record",
        sniff="cordriver.sources.tfrecord:is_tfrecord",
        records="cordriver.sources.tfrecord:count_records",
    ),
    FileFormat(
        "waymo_json",
        ("*.json",),
        "cordriver.sources.waymo_json:read_json",
        sniff="cordriver.sources.waymo_json:is_waymo_json",
    ),
)


def format_names() -> tuple[str, ...]:
    """The names of the :data:`FILE_FORMATS` (the choices of ``--source``)."""
    return tuple(f.source for f in FILE_FORMATS)


def file_format(name: str) -> FileFormat:
    """The :class:`FileFormat` called ``name``.

    Raises:
        InputError: no such format.
    """
    for fmt in FILE_FORMATS:
        if fmt.source == name:
            return fmt
    raise InputError(f"unknown file format {name!r}; known: {', '.join(format_names())}")


def _sniffs(fmt: FileFormat, path: Path) -> bool:
    if fmt.sniff is None:
        return True
    try:
        return bool(_call(fmt.sniff, path))
    except OSError:
        return False


def detect_format(path: str | os.PathLike) -> FileFormat | None:
    """The format of one file: the first whose name pattern matches and whose sniff accepts it,
    else the first whose sniff accepts it whatever its name, else the first whose pattern
    matches (its reader then says what is wrong); ``None`` when nothing fits."""
    path = Path(path)
    named = [f for f in FILE_FORMATS if f.matches_name(path.name)]
    for fmt in named:
        if _sniffs(fmt, path):
            return fmt
    for fmt in FILE_FORMATS:
        if fmt not in named and fmt.sniff is not None and _sniffs(fmt, path):
            return fmt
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
    """One scene of a file of format ``source`` (a :class:`FileFormat` name): the whole file, or
    record ``index`` of a multi-scene file. ``key`` is the resolved path, with ``#index`` for a
    record of a multi-scene file (an input of that form reads that record again)."""

    path: str
    source: str
    index: int | None = None

    @property
    def key(self) -> str:
        base = str(Path(self.path).resolve())
        return base if self.index is None else f"{base}#{self.index}"

    def load(self) -> Scene:
        fmt = file_format(self.source)
        if fmt.records is None:
            return _call(fmt.reader, self.path)
        return _call(fmt.reader, self.path, self.index or 0)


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


def file_refs(path: str | os.PathLike, fmt: FileFormat | None) -> list[SceneRef]:
    """The refs of one file read as ``fmt`` (``None``: the ScenarioNet reader, whose error then
    says why the file is no scenario); a multi-scene file gives one ref per record."""
    text = os.fspath(path)
    if fmt is None or fmt.source == "scenarionet":
        return [ScenarioNetFile(text)]
    if fmt.records is None:
        return [SourceFile(text, fmt.source)]
    try:
        count = int(_call(fmt.records, Path(text)))
    except SourceReadError as exc:
        return [UnreadableInput(text, exc.reason)]
    if count == 0:
        return [UnreadableInput(text, f"no records in this {fmt.source} file")]
    return [SourceFile(text, fmt.source, i) for i in range(count)]


def _folder_refs(folder: Path, source: str | None) -> list[SceneRef]:
    """Scene refs of every file (or scene folder) under ``folder`` in one of the formats, sorted."""
    formats = [file_format(source)] if source else list(FILE_FORMATS)
    folder_formats = [f for f in formats if f.folders]
    found: list[tuple[str, list[SceneRef]]] = []
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        here = Path(root)
        scene_dir = next((f for f in folder_formats if _sniffs(f, here)), None)
        if scene_dir is not None:
            dirs.clear()
            found.append((str(here), [SourceFile(str(here), scene_dir.source)]))
            continue
        for name in files:
            if name in _index_files():
                continue
            p = here / name
            fmt = next((f for f in formats if not f.folders and f.matches_name(name) and _sniffs(f, p)), None)
            if fmt is not None:
                found.append((str(p), file_refs(p, fmt)))
    return [ref for _, refs in sorted(found, key=lambda item: item[0]) for ref in refs]


def _record_input(text: str) -> SourceFile | None:
    """``FILE#N`` (the key of a record of a multi-scene file) as a ref, when FILE exists."""
    base, sep, index = text.rpartition("#")
    if not sep or not index.isdigit() or not Path(base).is_file():
        return None
    fmt = detect_format(base)
    if fmt is None or fmt.records is None:
        return None
    return SourceFile(base, fmt.source, int(index))


def expand_inputs(
    inputs: str | os.PathLike | Scene | SceneRef | Iterable, *, source: str | None = None
) -> list[SceneRef]:
    """One :class:`SceneRef` per scene named by ``inputs``, in order; no scene is read.

    Files stay as given (a missing one too: reading it reports "file not found"), their format
    detected by :func:`detect_format` (a multi-scene file, a TFRecord, gives one ref per
    record, counted from its framing); folders are searched recursively for the files of
    every format (ScenarioNet ``*.pkl`` but its index files, Waymo ``*.tfrecord*`` and
    ``*.json`` whose first bytes fit); globs are expanded; ``synthetic:N[:SEED]`` gives
    ``N`` seeds (``synthetic-reactive:N[:SEED]`` of the reactive family). ``source`` names the format of every file and folder input instead (the
    commands' ``--source NAME``; folders are then searched for that format only). An fsspec
    URL (``s3://bucket/scenes/``, ``gs://...``, ``file:///data/x.pkl``, ``memory://...``; the
    file system's package installed and configured as usual; ScenarioNet pickles only) is a
    file, a folder or a glob too, listed through fsspec (the
    only remote call here) and read through it in the worker. A folder without scenarios or a
    glob without matches becomes an :class:`UnreadableInput` (reported when read).

    Raises:
        InputError: a malformed ``synthetic:`` input (a usage error, not a data problem), or an
            unknown ``source``.
    """
    from cordriver.sources.scenarionet import expand_url

    forced = file_format(source) if source else None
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
        other = _other_format_refs(path) if forced is None else None
        if other is not None:
            refs.extend(other)
            continue
        if path.is_file():
            refs.extend(file_refs(text, forced or detect_format(path)))
            continue
        if path.is_dir():
            if forced is None and (
                fmt := next((f for f in FILE_FORMATS if f.folders and _sniffs(f, path)), None)
            ):
                refs.append(SourceFile(text, fmt.source))
                continue
            if forced is not None and forced.folders and _sniffs(forced, path):
                refs.append(SourceFile(text, forced.source))
                continue
            found = _folder_refs(path, source)
            if not found:
                patterns = ", ".join(p for f in ([forced] if forced else FILE_FORMATS) for p in f.patterns)
                what = (
                    f"no {forced.source} scene files ({patterns})"
                    if forced
                    else (f"no scenario .pkl files nor other scene files ({patterns})")
                )
                found = [UnreadableInput(text, f"directory contains {what}")]
            refs.extend(found)
            continue
        if (record := _record_input(text)) is not None:
            refs.append(record)
            continue
        if not glob.has_magic(text):  # reading it says "file not found"
            refs.extend(file_refs(text, forced or detect_format(path)))
            continue
        matches = sorted(Path(m) for m in glob.glob(text, recursive=True))
        matches = [m for m in matches if m.is_file() and m.name not in _index_files()]
        if not matches:
            refs.append(UnreadableInput(text, "no such file, directory or glob match"))
            continue
        for m in matches:
            refs.extend(file_refs(str(m), forced or detect_format(m)))
    return refs


def _index_files() -> set[str]:
    from cordriver.sources.scenarionet import INDEX_FILES

    return INDEX_FILES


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
    "FILE_FORMATS",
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
    "file_format",
    "file_refs",
    "format_names",
    "load_ref",
    "parse_synthetic",
    "read_inputs",
]
