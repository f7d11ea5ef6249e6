"""The one table of data sources: each source's name, how its inputs are found and detected,
its reader, its loader and the extra it needs.

Every command reads scenes through :func:`cordriver.sources.inputs.expand_inputs`, which asks
this table how to detect an input (by name pattern and a sniff of its first bytes, or, for
sources whose scenes are folders, a sniff of the folder) and which reader loads it;
``--source NAME`` picks one entry instead (:func:`check_source`). A reader whose heavy
dependency is an extra names the extra when it is missing (:func:`missing_extra`).

Nothing here imports a reader: the ``"module:function"`` strings are imported on first use.
"""

from __future__ import annotations

import fnmatch
import importlib
import importlib.util
from dataclasses import dataclass
from pathlib import Path

from cordriver.errors import InputError

FILES = "files"  # scenes are files (or folders) found by path, folder or glob
GENERATED = "generated"  # scenes are generated from an input spec NAME:N[:SEED]
DATAROOT = "dataroot"  # scenes are read from a dataset root given with --dataroot
KINDS = (FILES, GENERATED, DATAROOT)


@dataclass(frozen=True)
class Source:
    """One data source (one entry of :data:`SOURCES`).

    Attributes:
        name: the source's name (``--source NAME``, ``Scene.source`` of its readers' scenes).
        kind: :data:`FILES`, :data:`GENERATED` (named by the input ``NAME:N[:SEED]``) or
            :data:`DATAROOT` (``--source NAME --dataroot DIR``).
        summary: what an input of this source is, in a few words (``--help``, the docs).
        loader: ``"module:function"`` yielding the scenes of paths (:func:`get_source`).
        reader: ``"module:function"`` reading one scene: ``function(path)``, or
            ``function(path, index)`` for a source with ``records``; ``None`` for the other kinds.
        patterns: ``fnmatch`` patterns of the names of its files (searched for in folders).
        sniff: ``"module:function"`` ``(path) -> bool``: whether a file whose name matches holds
            this source, from a few bytes; ``None``: every matching name does.
        records: ``"module:function"`` ``(path) -> int``: the number of scenes of a multi-scene
            file, from its framing; ``None``: one scene per file.
        folder_sniff: ``"module:function"`` ``(folder) -> bool``: whether a folder is one scene
            of this source (its files are then not searched); ``None``: scenes are files only.
        scene_path: ``"module:function"`` ``(path) -> str``: the path a matching file stands for
            (an AV2 sensor log's table stands for its log folder); ``None``: the file itself.
        extra: the ``pip install 'cordriver[EXTRA]'`` extra its reader needs, or ``None``.
        requires: the modules of that extra the reader imports (checked by :func:`missing_extra`).
    """

    name: str
    kind: str
    summary: str
    loader: str
    reader: str | None = None
    patterns: tuple[str, ...] = ()
    sniff: str | None = None
    records: str | None = None
    folder_sniff: str | None = None
    scene_path: str | None = None
    extra: str | None = None
    requires: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"Source {self.name}: kind must be one of {KINDS}, got {self.kind!r}")
        if (self.kind == FILES) != (self.reader is not None):
            raise ValueError(f"Source {self.name}: a reader exactly for the kind {FILES!r}")

    def matches_name(self, name: str) -> bool:
        """Whether a file name matches one of :attr:`patterns`."""
        return any(fnmatch.fnmatch(name, p) for p in self.patterns)

    def sniffs(self, path: Path) -> bool:
        """Whether the file ``path`` (its name matching or not) holds this source by its bytes."""
        return self.sniff is None or _quiet_call(self.sniff, path)

    def sniffs_folder(self, path: Path) -> bool:
        """Whether the folder ``path`` is one scene of this source."""
        return self.folder_sniff is not None and _quiet_call(self.folder_sniff, path)

    def path_of(self, path: str) -> str:
        """The path a file of this source stands for (:attr:`scene_path`)."""
        return path if self.scene_path is None else str(call(self.scene_path, path))

    def read(self, path: str, index: int | None = None):
        """The scene at ``path`` (record ``index`` of a multi-scene file)."""
        if self.records is None:
            return call(self.reader, path)
        return call(self.reader, path, index or 0)


def call(spec: str, *args):
    """Call ``"module:function"`` with ``args`` (the module imported on first use)."""
    module, func = spec.split(":")
    return getattr(importlib.import_module(module), func)(*args)


def _quiet_call(spec: str, path: Path) -> bool:
    try:
        return bool(call(spec, path))
    except OSError:
        return False


# Detection order: a file goes to the first file source whose pattern matches its name and whose
# sniff accepts it (cordriver.sources.inputs.detect_source). Adding a source is one entry here.
SOURCES: dict[str, Source] = {
    s.name: s
    for s in (
        Source(
            "scenarionet",
            FILES,
            "ScenarioNet / MetaDrive scenario pickles (*.pkl, every layout)",
            "cordriver.sources.scenarionet:iter_scenes",
            "cordriver.sources.scenarionet:read_scenario",
            patterns=("*.pkl",),
        ),
        Source(
            "waymo",
            FILES,
            "Waymo Open Motion TFRecords of Scenario protos or tf.Examples (one scene per record)",
            "cordriver.sources.waymo:iter_scenes",
            "cordriver.sources.waymo:read_record",
            patterns=("*.tfrecord", "*.tfrecord-*", "*.tfrecords"),
            sniff="cordriver.sources.tfrecord:is_tfrecord",
            records="cordriver.sources.tfrecord:count_records",
            extra="waymo",
            requires=("google.protobuf", "google_crc32c"),
        ),
        Source(
            "waymo_json",
            FILES,
            "Waymo scenarios as nocturne / GPUDrive JSON (*.json)",
            "cordriver.sources.waymo_json:iter_scenes",
            "cordriver.sources.waymo_json:read_json",
            patterns=("*.json",),
            sniff="cordriver.sources.waymo_json:is_waymo_json",
        ),
        Source(
            "argoverse2",
            FILES,
            "Argoverse 2 sensor log folders and motion-forecasting scenario_*.parquet",
            "cordriver.sources.argoverse2:iter_scenes",
            "cordriver.sources.argoverse2:read_scene",
            patterns=("scenario_*.parquet", "*.feather"),
            sniff="cordriver.sources.argoverse2:is_av2_file",
            folder_sniff="cordriver.sources.argoverse2:is_sensor_log",
            scene_path="cordriver.sources.argoverse2:scene_path",
        ),
        Source(
            "commonroad",
            FILES,
            "CommonRoad scenario XML (*.xml with a commonRoad root)",
            "cordriver.sources.commonroad:iter_scenes",
            "cordriver.sources.commonroad:read_scenario",
            patterns=("*.xml",),
            sniff="cordriver.sources.commonroad:is_commonroad_xml",
        ),
        Source(
            "nuscenes",
            DATAROOT,
            "a nuScenes dataroot (--source nuscenes --dataroot DIR)",
            "cordriver.sources.nuscenes:iter_scenes",
            folder_sniff="cordriver.sources.nuscenes:is_dataroot",
        ),
        Source(
            "synthetic",
            GENERATED,
            "generated scenes (input synthetic:N[:SEED])",
            "cordriver.sources.synthetic:generate_scenes",
        ),
        Source(
            "synthetic-reactive",
            GENERATED,
            "generated scenes where the ego reacts to an event (input synthetic-reactive:N[:SEED])",
            "cordriver.sources.synthetic_reactive:generate_reactive_scenes",
        ),
    )
}
"""Every source by name, file sources in detection order."""


def file_sources() -> tuple[Source, ...]:
    """The sources of kind :data:`FILES`, in detection order."""
    return tuple(s for s in SOURCES.values() if s.kind == FILES)


def source_names(*kinds: str) -> tuple[str, ...]:
    """The names of the sources of ``kinds`` (default: all), in table order."""
    return tuple(s.name for s in SOURCES.values() if not kinds or s.kind in kinds)


def missing_extra(source: Source) -> str | None:
    """Why ``source`` cannot be read here (``"the waymo extra (protobuf ...) is not installed:
    pip install 'cordriver[waymo]'"``), or ``None`` when its reader's modules are installed."""
    missing = [m for m in source.requires if not _importable(m)]
    if not missing:
        return None
    return (
        f"reading {source.name} inputs needs the {source.extra} extra ({', '.join(missing)} not installed): "
        f"pip install 'cordriver[{source.extra}]'"
    )


def _importable(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def find_source(name: str) -> Source:
    """The :class:`Source` called ``name``.

    Raises:
        InputError: no such source (one line naming it and the known ones).
    """
    if name not in SOURCES:
        raise InputError(f"unknown source {name!r}; known: {', '.join(SOURCES)}")
    return SOURCES[name]


def check_source(name: str) -> Source:
    """The file source ``--source NAME`` picks, checked before any input is read.

    Raises:
        InputError: an unknown name, a source that is not read from files (``nuscenes`` needs
            ``--dataroot``, ``synthetic`` is the input ``synthetic:N``), or its extra missing;
            each one line naming the source (and the extra to install).
    """
    if name not in SOURCES:
        raise InputError(f"unknown --source {name!r}; file sources: {', '.join(source_names(FILES))}")
    source = SOURCES[name]
    if source.kind == DATAROOT:
        raise InputError(
            f"--source {name} reads a dataset root with --dataroot DIR (info, annotate, eval, features build, "
            "train, predict, closedloop), not INPUT files"
        )
    if source.kind == GENERATED:
        raise InputError(
            f"--source {name}: generated scenes are named by the input {name}:N[:SEED], not by --source"
        )
    reason = missing_extra(source)
    if reason is not None:
        raise InputError(f"--source {name}: {reason}")
    return source


def loader(name: str):
    """The loader function of source ``name`` (``loader(paths)`` yields its scenes)."""
    module, func = find_source(name).loader.split(":")
    return getattr(importlib.import_module(module), func)


__all__ = [
    "DATAROOT",
    "FILES",
    "GENERATED",
    "KINDS",
    "SOURCES",
    "Source",
    "call",
    "check_source",
    "file_sources",
    "find_source",
    "loader",
    "missing_extra",
    "source_names",
]
