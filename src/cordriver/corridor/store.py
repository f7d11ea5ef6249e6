"""The corridor annotation file: one Parquet table per dataset, and the per-shard part files.

Output file (format ``cordriver.corridors``, version :data:`FORMAT_VERSION`): one Parquet
table, one row per sample, sorted by ``(scene_id, keyframe)``. Columns:

==================  ====================================  ===========================================
column              type                                  meaning
==================  ====================================  ===========================================
scene_id            string                                scene id from the source
keyframe            int32                                 position in ``Scene.keyframes``
token               string                                the source's sample token, or ``""``
timestamp_s         float64                               keyframe time in the log, seconds
ego_pose_global     fixed_size_list<float64>[3]           ``[x, y, yaw]`` of the sample's ego frame
corridor            fixed_size_list<float64>[F * 5]       ``(F, 5)`` ``[cx, cy, yaw, length, width]``,
                                                          sample's ego frame; zeros where not valid
valid               fixed_size_list<bool>[F]              step has a rectangle
status              fixed_size_list<int8>[F]              :class:`~cordriver.corridor.mer.MerStatus`
num_points          fixed_size_list<int32>[F]             obstacle points in the step's region
==================  ====================================  ===========================================

Schema metadata (UTF-8 JSON values): ``cordriver.format``, ``cordriver.format_version``,
``cordriver.version`` (code version), ``cordriver.config`` (the :class:`CorridorConfig`),
``cordriver.config_hash``, ``cordriver.num_future``, ``cordriver.scenes`` (per scene: id,
input, source, vehicle parameters, number of samples).

A part file (format ``cordriver.corridors.part``) holds the rows of the scenes of one shard
in the same columns, with ``cordriver.config_hash`` and ``cordriver.scenes`` (in row order)
in its metadata; :func:`merge_parts` turns parts into the output table.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cordriver._io import atomic_path
from cordriver._version import __version__
from cordriver.corridor.annotate import CorridorRows
from cordriver.corridor.obstacles import CorridorConfig
from cordriver.errors import SourceReadError
from cordriver.scene import Scene

logger = logging.getLogger(__name__)

FORMAT_NAME = "cordriver.corridors"
FORMAT_VERSION = 1
PART_FORMAT_NAME = FORMAT_NAME + ".part"
COMPRESSION = "zstd"


# --------------------------------------------------------------------------------------------
# Table conversion and writing
# --------------------------------------------------------------------------------------------


def _fixed(values: np.ndarray, pa_type: pa.DataType) -> pa.FixedSizeListArray:
    values = np.ascontiguousarray(values)
    width = int(np.prod(values.shape[1:]))
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), type=pa_type), width)


def to_table(rows: CorridorRows) -> pa.Table:
    """The columns of the annotation file for ``rows`` (no metadata)."""
    return pa.table(
        {
            "scene_id": pa.array(list(rows.scene_id), pa.string()),
            "keyframe": pa.array(rows.keyframe, pa.int32()),
            "token": pa.array(list(rows.token), pa.string()),
            "timestamp_s": pa.array(rows.timestamp_s, pa.float64()),
            "ego_pose_global": _fixed(rows.ego_pose_global, pa.float64()),
            "corridor": _fixed(rows.corridor, pa.float64()),
            "valid": _fixed(rows.valid, pa.bool_()),
            "status": _fixed(rows.status, pa.int8()),
            "num_points": _fixed(rows.num_points, pa.int32()),
        }
    )


def empty_table(num_future: int) -> pa.Table:
    """A table with the annotation columns and no rows."""
    f = num_future
    return to_table(
        CorridorRows(
            (),
            np.zeros(0, np.int32),
            (),
            np.zeros(0),
            np.zeros((0, 3)),
            np.zeros((0, f, 5)),
            np.zeros((0, f), bool),
            np.zeros((0, f), np.int8),
            np.zeros((0, f), np.int32),
        )
    )


def with_metadata(table: pa.Table, meta: dict) -> pa.Table:
    """``table`` with ``meta`` as its schema metadata (values JSON-encoded)."""
    return table.replace_schema_metadata({k: json.dumps(v) for k, v in meta.items()})


def write_table_atomic(table: pa.Table, path: str | os.PathLike) -> None:
    """Write a Parquet file through a temporary file beside it (see :func:`cordriver._io.atomic_path`)."""
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression=COMPRESSION)


def scene_meta(scene: Scene, key: str, num_samples: int) -> dict:
    """The ``cordriver.scenes`` entry of one scene."""
    return {
        "scene_id": scene.scene_id,
        "input": key,
        "source": scene.source,
        "num_samples": num_samples,
        "vehicle": dataclasses.asdict(scene.vehicle),
    }


def output_metadata(config: CorridorConfig, scenes: Iterable[dict]) -> dict:
    """The schema metadata of an annotation file written with ``config``."""
    return {
        "cordriver.format": FORMAT_NAME,
        "cordriver.format_version": FORMAT_VERSION,
        "cordriver.version": __version__,
        "cordriver.config": config.to_dict(),
        "cordriver.config_hash": config.config_hash(),
        "cordriver.num_future": config.num_future,
        "cordriver.scenes": sorted(scenes, key=lambda s: (s["scene_id"], s["input"])),
    }


# --------------------------------------------------------------------------------------------
# Part files (one per shard) and merging
# --------------------------------------------------------------------------------------------


def write_part(
    path: str | os.PathLike, tables: Sequence[pa.Table], scenes: Sequence[dict], config_hash: str
) -> None:
    """Write the rows of a shard's scenes (``tables[i]`` belongs to ``scenes[i]``) atomically."""
    if len(tables) != len(scenes):
        raise ValueError(f"write_part: {len(tables)} tables for {len(scenes)} scenes")
    meta = {
        "cordriver.format": PART_FORMAT_NAME,
        "cordriver.format_version": FORMAT_VERSION,
        "cordriver.config_hash": config_hash,
        "cordriver.scenes": list(scenes),
    }
    table = pa.concat_tables(tables) if len(tables) > 1 else tables[0]
    write_table_atomic(with_metadata(table, meta), path)


@dataclass(frozen=True)
class PartScene:
    """The rows of one scene in a part file."""

    table: pa.Table = field(repr=False)
    meta: dict


def read_part_table(path: str | os.PathLike) -> tuple[pa.Table, dict] | None:
    """A Parquet part's table (without its metadata) and its JSON metadata; None when unreadable.

    Shared by the annotation and closed-loop parts: a damaged part is logged and recomputed.
    """
    try:
        table = pq.read_table(path)
        meta = {k.decode(): json.loads(v) for k, v in (table.schema.metadata or {}).items()}
    except Exception as exc:  # noqa: BLE001 - a damaged part is simply recomputed
        logger.warning("ignoring unreadable part file %s (%s)", path, exc)
        return None
    return table.replace_schema_metadata(None), meta


def read_part(path: str | os.PathLike, config_hash: str) -> list[PartScene] | None:
    """The scenes of a part file, or None if it is unusable (unreadable, another config)."""
    got = read_part_table(path)
    if got is None:
        return None
    table, meta = got
    if (
        meta.get("cordriver.format") != PART_FORMAT_NAME
        or meta.get("cordriver.format_version") != FORMAT_VERSION
        or meta.get("cordriver.config_hash") != config_hash
    ):
        return None
    scenes = meta.get("cordriver.scenes", [])
    if sum(s["num_samples"] for s in scenes) != table.num_rows:
        logger.warning("ignoring part file %s: its row count does not match its scenes", path)
        return None
    out, offset = [], 0
    for s in scenes:
        out.append(PartScene(table.slice(offset, s["num_samples"]), s))
        offset += s["num_samples"]
    return out


@dataclass(frozen=True)
class MergeResult:
    """The output table of :func:`merge_parts` and what was left out.

    Attributes:
        table: all rows, sorted by ``(scene_id, keyframe)``, without metadata.
        scenes: the ``cordriver.scenes`` entries of the rows.
        duplicates: ``(input, scene_id, kept_input)`` of scenes left out because another
            input with the same scene id sorts first (rows are keyed by scene id).
    """

    table: pa.Table = field(repr=False)
    scenes: list[dict]
    duplicates: list[tuple[str, str, str]]


def merge_parts(
    parts: Iterable[PartScene], num_future: int, previous: pa.Table | None = None, previous_scenes=()
) -> MergeResult:
    """Merge the scenes of part files (and the rows of a previous output) into one table.

    Of two inputs with the same scene id the one whose input sorts first is kept; a scene
    already in ``previous_scenes`` (same input) is not added again.
    """
    tables, scenes_meta, merged_ids = [], {}, {}
    if previous is not None:
        tables.append(previous)
        for s in previous_scenes:
            scenes_meta[s["input"]] = s
            merged_ids[s["scene_id"]] = s["input"]
    duplicates = []
    for part in sorted(parts, key=lambda p: (p.meta["scene_id"], p.meta["input"])):
        smeta = part.meta
        if smeta["input"] in scenes_meta:  # already merged from the previous output
            continue
        if smeta["scene_id"] in merged_ids:
            duplicates.append((smeta["input"], smeta["scene_id"], merged_ids[smeta["scene_id"]]))
            continue
        tables.append(part.table)
        scenes_meta[smeta["input"]] = smeta
        merged_ids[smeta["scene_id"]] = smeta["input"]
    merged = pa.concat_tables(tables) if tables else empty_table(num_future)
    if merged.num_rows:
        merged = merged.sort_by([("scene_id", "ascending"), ("keyframe", "ascending")])
    return MergeResult(merged, list(scenes_meta.values()), duplicates)


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def _read_meta(schema: pa.Schema, path: Path) -> dict:
    raw = schema.metadata or {}
    try:
        meta = {k.decode(): json.loads(v) for k, v in raw.items() if k.decode().startswith("cordriver.")}
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SourceReadError(path, f"corrupt cordriver metadata ({exc})") from None
    if meta.get("cordriver.format") != FORMAT_NAME:
        raise SourceReadError(
            path, f"not a cordriver corridor file (format {meta.get('cordriver.format')!r})"
        )
    if meta.get("cordriver.format_version") != FORMAT_VERSION:
        raise SourceReadError(
            path, f"format version {meta.get('cordriver.format_version')!r}, this code reads {FORMAT_VERSION}"
        )
    return meta


@dataclass(frozen=True)
class CorridorAnnotations(CorridorRows):
    """A loaded annotation file: :class:`CorridorRows` sorted by (scene_id, keyframe).

    Attributes:
        (those of :class:`CorridorRows`), and
        config: the :class:`CorridorConfig` the file was made with.
        metadata: the file's ``cordriver.*`` metadata (decoded JSON).
    """

    config: CorridorConfig
    metadata: dict = field(repr=False)

    def index(self, scene_id: str, keyframe: int) -> int:
        """Row of ``(scene_id, keyframe)``; raises :class:`KeyError` when absent."""
        rows = self._rows()
        key = (scene_id, int(keyframe))
        if key not in rows:
            raise KeyError(f"no annotation for scene {scene_id!r} keyframe {keyframe}")
        return rows[key]

    def _rows(self) -> dict[tuple[str, int], int]:
        cache = self.__dict__.get("_row_cache")
        if cache is None:
            cache = {
                (s, int(k)): i for i, (s, k) in enumerate(zip(self.scene_id, self.keyframe, strict=True))
            }
            object.__setattr__(self, "_row_cache", cache)
        return cache

    def scene_ids(self) -> list[str]:
        return sorted(set(self.scene_id))

    def scene_inputs(self) -> dict[str, str]:
        """scene id -> the input (file path or description) it was annotated from."""
        return {s["scene_id"]: s["input"] for s in self.metadata.get("cordriver.scenes", [])}


def read_table(path: str | os.PathLike) -> tuple[pa.Table, dict]:
    """The table of an annotation file (without schema metadata) and its ``cordriver.*`` metadata.

    Raises:
        SourceReadError: missing, unreadable or not a cordriver corridor file of this version.
    """
    path = Path(path)
    try:
        table = pq.read_table(path)
    except FileNotFoundError:
        raise SourceReadError(path, "file not found") from None
    except (OSError, pa.ArrowException) as exc:
        raise SourceReadError(path, f"not a readable Parquet file ({exc})") from None
    meta = _read_meta(table.schema, path)
    return table.replace_schema_metadata(None), meta


def load_annotations(path: str | os.PathLike) -> CorridorAnnotations:
    """Read a corridor annotation file (written by ``cordriver annotate``).

    Raises:
        SourceReadError: missing, unreadable or not a cordriver corridor file of this version.
    """
    table, meta = read_table(path)
    f = int(meta["cordriver.num_future"])
    n = table.num_rows

    def fixed(name: str, shape: tuple[int, ...], dtype) -> np.ndarray:
        col = table.column(name).combine_chunks()
        return np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype).reshape(n, *shape)

    return CorridorAnnotations(
        scene_id=tuple(table.column("scene_id").to_pylist()),
        keyframe=table.column("keyframe").to_numpy().astype(np.int32),
        token=tuple(table.column("token").to_pylist()),
        timestamp_s=table.column("timestamp_s").to_numpy().astype(np.float64),
        ego_pose_global=fixed("ego_pose_global", (3,), np.float64),
        corridor=fixed("corridor", (f, 5), np.float64),
        valid=fixed("valid", (f,), bool),
        status=fixed("status", (f,), np.int8),
        num_points=fixed("num_points", (f,), np.int32),
        config=CorridorConfig.from_dict(meta["cordriver.config"]),
        metadata=meta,
    )


__all__ = [
    "COMPRESSION",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "PART_FORMAT_NAME",
    "CorridorAnnotations",
    "MergeResult",
    "PartScene",
    "empty_table",
    "load_annotations",
    "merge_parts",
    "output_metadata",
    "read_part",
    "read_table",
    "scene_meta",
    "to_table",
    "with_metadata",
    "write_part",
    "write_table_atomic",
]
