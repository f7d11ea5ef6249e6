"""Datasets of planner features: the versioned on-disk feature cache, its torch Dataset, splits.

Cache layout (format ``cordriver.features``, version :data:`CACHE_FORMAT_VERSION`), one folder:

* ``manifest.json``: format, version, the cache ``key``, the :class:`FeatureConfig` and
  :class:`PerceptionNoise`, the corridor source, the inputs' identities, per scene its id,
  input, data source (``Scene.source``, so that a cache of mixed sources can be split by it),
  first row and sample count, per field its dtype and shape, and what is missing:
  ``failed`` (inputs that could not be built, with the reason; the next build tries them
  again), ``skipped`` (those and the duplicate scene ids left out) and ``complete``;
* ``<field>.npy``: one array per :data:`~cordriver.model.features.FIELDS` entry, leading axis
  = samples, sorted by ``(scene_id, keyframe)``; plain ``.npy`` files, opened with
  ``np.load(mmap_mode="r")``;
* ``sample_id.npy``: ``(N,)`` unicode ``"{scene_id}/{keyframe}"``.

The key is a hash of the data identity (the SHA-256 of every input file, or the content of
in-memory scenes, or the synthetic seeds and generator config), the feature config and noise
hashes, the corridor source (the annotation file's SHA-256, or the annotation config when
computed on the fly), the sample selection and the format version. The same key always gives
the same bytes, whatever the number of workers; a build whose key matches a complete cache
in the folder is a no-op, one whose key matches a cache with failed inputs builds those again
(:func:`build_cache`), and a folder with another key is only replaced with ``overwrite=True``.
The inputs are built by :func:`cordriver.runner.run_shards` (:class:`FeatureJob`): resumable
part files, and a dead worker loses only the inputs it had in flight.

:class:`FeatureDataset` reads a cache (memory-mapped) for ``torch.utils.data.DataLoader``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cordriver._io import atomic_path, atomic_write_text, is_url, open_binary
from cordriver._version import __version__
from cordriver.errors import CordriverError, DataQualityWarning, InputError, SourceReadError
from cordriver.model.config import FEATURES_DEFAULT, NOISE_OFF, FeatureConfig, PerceptionNoise
from cordriver.model.features import FIELDS, FeatureBatch, build_feature_arrays, field_shape
from cordriver.runner import SceneReport, Shard
from cordriver.scene import EGO_STATUS_RULE, Sample, SampleConfig, Scene, iter_samples

logger = logging.getLogger(__name__)

CACHE_FORMAT = "cordriver.features"
CACHE_FORMAT_VERSION = 1
MANIFEST = "manifest.json"

ProgressFn = Callable[["JobReport | None", int, "int | None"], None]


# --------------------------------------------------------------------------------------------
# Inputs and their identity
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneInput:
    """One unit of work: a :class:`~cordriver.sources.SceneRef` and its data identity.

    Attributes:
        identity: what the cache key records for the input (the SHA-256 of a file, the seed
            and generator config of a synthetic scene, a content hash of an in-memory scene);
            also the tie-break of the scene order in the cache.
        ref: the scene reference (loaded in the worker; picklable).
    """

    identity: str
    ref: object

    @property
    def key(self) -> str:
        """What :func:`cordriver.runner.run_shards` tracks the input by: its data identity."""
        return self.identity

    @property
    def label(self) -> str:
        """The input as reported (the ref's key: a resolved path or ``scene:<id>``)."""
        return self.ref.key

    def read(self, strict: bool = False):
        """The :class:`~cordriver.sources.ReadResult` of loading the ref (the bad-input policy)."""
        from cordriver.sources import load_ref

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DataQualityWarning)
            return load_ref(self.ref, strict=strict)


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (hex); of a scene folder (an AV2 sensor log), of every file
    under it: their relative paths and hashes, sorted by path."""
    if not is_url(os.fspath(path)) and Path(path).is_dir():
        root = Path(path)
        h = hashlib.sha256()
        for p in sorted(q for q in root.rglob("*") if q.is_file()):
            h.update(f"{p.relative_to(root).as_posix()}\0{file_sha256(p)}\n".encode())
        return h.hexdigest()
    h = hashlib.sha256()
    with open_binary(path) as f:  # a local path or an fsspec URL
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def scene_fingerprint(scene: Scene) -> str:
    """SHA-256 of a scene's content (ids, tracks, map, keyframes, vehicle): its data identity."""
    h = hashlib.sha256()
    h.update(
        json.dumps([scene.scene_id, scene.source, scene.dt_s, dataclasses.asdict(scene.vehicle)]).encode()
    )
    arrays = [
        scene.timestamps_s,
        scene.ego.poses,
        scene.ego.velocity,
        scene.ego.valid,
        scene.agents.category,
        scene.agents.boxes,
        scene.agents.velocity,
        scene.agents.valid,
        scene.keyframes,
    ]
    for pl in scene.map.layers().values():
        arrays += [pl.points, pl.offsets, pl.closed]
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    h.update("\0".join(scene.agents.ids).encode())
    h.update("\0".join(scene.keyframe_tokens).encode())
    return h.hexdigest()


def resolve_inputs(inputs: Iterable[str | os.PathLike | Scene]) -> list[SceneInput]:
    """Inputs -> :class:`SceneInput` list (files hashed; folders, globs and ``synthetic:N`` expanded).

    Inputs are those of :func:`cordriver.sources.expand_inputs`: ScenarioNet files, folders,
    globs, ``synthetic:N[:SEED]`` (generated in the workers), in-memory scenes (any source,
    e.g. ``cordriver.sources.nuscenes.iter_scenes``) or scene refs. An input that names
    nothing is kept (it fails when read, and is skipped or stops a strict run). The same
    input twice is kept once.

    Raises:
        InputError: a malformed ``synthetic:`` input.
    """
    from cordriver.sources import expand_inputs
    from cordriver.sources.inputs import (
        InMemoryScene,
        ReactiveSeed,
        ScenarioNetFile,
        SourceFile,
        SyntheticSeed,
    )

    if isinstance(inputs, (str, os.PathLike, Scene)):
        inputs = [inputs]
    out: list[SceneInput] = []
    seen: set[str] = set()
    for ref in expand_inputs(list(inputs)):
        if isinstance(ref, (ScenarioNetFile, SourceFile)):
            record = f"#{ref.index}" if isinstance(ref, SourceFile) and ref.index is not None else ""
            try:
                identity = f"file:{file_sha256(ref.path)}{record}"
            except OSError as exc:
                identity = f"unreadable:{ref.key}:{type(exc).__name__}"
        elif isinstance(ref, SyntheticSeed):
            from cordriver.sources.synthetic import SYNTHETIC_DEFAULT

            config = ref.config or SYNTHETIC_DEFAULT
            identity = f"synthetic:{ref.seed}:{hashlib.sha256(repr(config).encode()).hexdigest()[:16]}"
        elif isinstance(ref, ReactiveSeed):
            from cordriver.sources.synthetic_reactive import REACTIVE_DEFAULT

            config = ref.config or REACTIVE_DEFAULT
            identity = (
                f"synthetic-reactive:{ref.seed}:{hashlib.sha256(repr(config).encode()).hexdigest()[:16]}"
            )
        elif isinstance(ref, InMemoryScene):
            identity = f"scene:{scene_fingerprint(ref.scene)}"
        else:
            identity = f"ref:{ref.key}"
        if identity not in seen:
            seen.add(identity)
            out.append(SceneInput(identity, ref))
    return out


# --------------------------------------------------------------------------------------------
# Corridor source
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CorridorSource:
    """Where the ``corridor`` targets come from.

    Attributes:
        mode: ``"none"`` (no targets, ``corridor_valid`` False), ``"file"`` (an annotation
            file written by ``cordriver annotate``) or ``"compute"`` (annotated on the fly with
            :func:`cordriver.corridor.annotate_samples`; slow, the MER runs per sample).
        path: the annotation file for ``"file"``.
        config: the :class:`~cordriver.corridor.CorridorConfig` for ``"compute"`` (None: PAPER).
    """

    mode: str = "none"
    path: str = ""
    config: object | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("none", "file", "compute"):
            raise InputError(f"CorridorSource.mode must be none, file or compute, got {self.mode!r}")
        if self.mode == "file" and not self.path:
            raise InputError("CorridorSource: mode 'file' needs a path")

    def corridor_config(self):
        from cordriver.corridor import PAPER

        return self.config if self.config is not None else PAPER

    def identity(self) -> str:
        if self.mode == "file":
            if not Path(self.path).is_file():
                raise SourceReadError(self.path, "annotation file not found")
            return f"file:{file_sha256(self.path)}"
        if self.mode == "compute":
            return f"compute:{self.corridor_config().config_hash()}"
        return "none"

    def load(self):
        """The loaded annotation file (``"file"``), else None."""
        if self.mode != "file":
            return None
        from cordriver.corridor import load_annotations

        return load_annotations(self.path)


# --------------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class JobReport:
    """What happened to one input."""

    input: str
    scene_id: str = ""
    num_samples: int = 0
    error: str = ""
    build_s: float = 0.0


@dataclass(frozen=True)
class CacheSummary:
    """Result of :func:`build_cache`.

    Attributes:
        path: the cache folder. key: its key. up_to_date: the folder already held this key
        and nothing was added (complete, or the failed inputs failed again when retried).
        num_scenes / num_samples: in the cache. reports: one per input tried this time
        (failures carry ``error``; when nothing was tried, the inputs left out when the cache
        was built). wall_s: seconds for the whole call.
    """

    path: str
    key: str
    up_to_date: bool
    num_scenes: int
    num_samples: int
    reports: tuple[JobReport, ...] = ()
    wall_s: float = 0.0

    @property
    def failed(self) -> list[JobReport]:
        return [r for r in self.reports if r.error]

    @property
    def samples_per_s(self) -> float:
        return self.num_samples / self.wall_s if self.wall_s > 0 and not self.up_to_date else 0.0


def cache_key(
    identities: Sequence[str],
    config: FeatureConfig,
    noise: PerceptionNoise,
    corridor_identity: str,
    full_future_only: bool,
) -> str:
    """The cache key: SHA-256 over the sorted data identities, config hashes and format version."""
    payload = {
        "format": CACHE_FORMAT,
        "format_version": CACHE_FORMAT_VERSION,
        "data": sorted(identities),
        "features": config.config_hash(),
        "noise": noise.config_hash() if noise.enabled else "off",
        "corridors": corridor_identity,
        "full_future_only": bool(full_future_only),
        "ego_status": EGO_STATUS_RULE,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class _BuildSpec:
    config: FeatureConfig
    noise: PerceptionNoise
    corridors: CorridorSource
    full_future_only: bool
    parts_dir: str


_ANNOTATIONS: dict[str, object] = {}  # path -> loaded annotations, shared with forked workers


def _annotations(source: CorridorSource):
    if source.mode != "file":
        return None
    if source.path not in _ANNOTATIONS:
        _ANNOTATIONS[source.path] = source.load()
    return _ANNOTATIONS[source.path]


def _sample_config(spec: _BuildSpec) -> SampleConfig:
    sc = spec.config.sample_config()
    if spec.corridors.mode == "compute":
        cc = spec.corridors.corridor_config()
        sc = dataclasses.replace(sc, num_future=max(sc.num_future, cc.num_future), path_window_s=cc.t_ego_s)
    return sc


def samples_of(scene: Scene, config: FeatureConfig, full_future_only: bool = False) -> list[Sample]:
    """The samples of a scene as the cache cuts them (every keyframe where the ego is valid)."""
    return list(iter_samples(scene, config.sample_config(), full_future_only))


def _part_path(parts_dir: str | os.PathLike, identity: str) -> Path:
    return Path(parts_dir) / (hashlib.sha256(identity.encode()).hexdigest()[:24] + ".npz")


def _build_one(item: SceneInput, spec: _BuildSpec, parts_dir: Path) -> SceneReport:
    """Build one input's features into its part file (runs in a worker); never raises."""
    t0 = time.perf_counter()
    scene_id = ""
    try:
        result = item.read()
        if not result.ok:
            return SceneReport(item.key, error=result.error)
        scene = result.scene
        scene_id = scene.scene_id
        samples = list(iter_samples(scene, _sample_config(spec), spec.full_future_only))
        corridors = _annotations(spec.corridors)
        if spec.corridors.mode == "compute" and samples:
            from cordriver.corridor import annotate_samples

            corridors = annotate_samples(samples, spec.corridors.corridor_config())
        arrays = build_feature_arrays(samples, spec.config, corridors, spec.noise)
        arrays["sample_id"] = np.array([s.sample_id for s in samples], dtype=str)
        meta = json.dumps(
            {"scene_id": scene_id, "input": item.label, "identity": item.identity, "source": scene.source}
        )
        arrays["meta"] = np.array(meta)
        with atomic_path(_part_path(parts_dir, item.identity)) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        build_s = time.perf_counter() - t0
        return SceneReport(
            item.key, scene_id, ok=True, num_samples=len(samples), timings_s={"build": build_s}
        )
    except CordriverError as exc:
        return SceneReport(item.key, scene_id, error=f"{type(exc).__name__}: {exc}")
    except Exception as exc:  # noqa: BLE001 - one broken input must not end a long run; reported per input
        logger.exception("features of %s failed", item.label)
        return SceneReport(item.key, scene_id, error=f"unexpected {type(exc).__name__}: {exc}")


@dataclass(frozen=True)
class FeatureJob:
    """The feature cache's :class:`~cordriver.runner.ShardJob`: each input into one part file.

    A shard's refs are :class:`SceneInput` items (their ``key`` is the data identity, so two
    inputs with the same label but other content are two items); each is built into
    ``<parts_dir>/<hash of its identity>.npz`` (written atomically), and the runner records the
    shard's manifest after them. ``job_hash`` is the cache key: parts of another key are ignored.
    """

    spec: _BuildSpec
    key: str
    name: str = "features"

    @property
    def job_hash(self) -> str:
        return self.key

    def run_shard(self, shard: Shard, parts_dir: Path) -> list[SceneReport]:
        return [_build_one(item, self.spec, Path(parts_dir)) for item in shard.refs]


def read_manifest(path: str | os.PathLike) -> dict:
    """The manifest of a cache folder.

    Raises:
        SourceReadError: no readable manifest, or another format or format version.
    """
    mpath = Path(path) / MANIFEST
    try:
        manifest = json.loads(mpath.read_text())
    except FileNotFoundError:
        raise SourceReadError(mpath, "no feature cache here (manifest.json missing)") from None
    except (OSError, ValueError) as exc:
        raise SourceReadError(mpath, f"unreadable manifest ({exc})") from None
    if manifest.get("format") != CACHE_FORMAT:
        raise SourceReadError(mpath, f"not a {CACHE_FORMAT} cache (format {manifest.get('format')!r})")
    if manifest.get("format_version") != CACHE_FORMAT_VERSION:
        raise SourceReadError(
            mpath,
            f"cache format version {manifest.get('format_version')}, this code reads {CACHE_FORMAT_VERSION}; "
            "rebuild it with `cordriver features build`",
        )
    return manifest


DUPLICATE_PREFIX = "duplicate scene id"


def _duplicate_identities(manifest: dict, jobs: Sequence[SceneInput]) -> set[str]:
    """Identities the manifest left out as duplicate scene ids (by design, not failures)."""
    by_label = {j.label: j.identity for j in jobs}
    out = set()
    for r in manifest.get("skipped", []):
        if r.get("reason", "").startswith(DUPLICATE_PREFIX):
            identity = r.get("identity") or by_label.get(r.get("input", ""))
            if identity:
                out.add(identity)
    return out


@dataclass(frozen=True)
class _Piece:
    """One scene's rows for the merge: from a part file, or from the cache being extended."""

    scene_id: str
    identity: str
    label: str
    num_samples: int
    part: Path | None = None  # the part file, or None: rows [first, first + n) of the old cache
    first: int = 0
    source: str = ""  # Scene.source ("" in caches built before it was recorded)


def _old_pieces(manifest: dict, labels: dict[str, str]) -> list[_Piece]:
    """The scenes of the cache being extended (under their labels of this build)."""
    return [
        _Piece(
            s["scene_id"],
            s["identity"],
            labels.get(s["identity"], s["input"]),
            s["num_samples"],
            None,
            s["first"],
            s.get("source", ""),
        )
        for s in manifest["scenes"]
        if s["identity"] in labels
    ]


def build_cache(
    inputs: Iterable[str | os.PathLike | Scene] | Sequence[SceneInput],
    output: str | os.PathLike,
    config: FeatureConfig = FEATURES_DEFAULT,
    *,
    noise: PerceptionNoise = NOISE_OFF,
    corridors: CorridorSource = CorridorSource(),
    full_future_only: bool = False,
    workers: int = 1,
    executor=None,
    overwrite: bool = False,
    strict: bool = False,
    progress: ProgressFn | None = None,
) -> CacheSummary:
    """Build the feature cache of ``inputs`` in the folder ``output`` (format: module docstring).

    The inputs run as a :class:`FeatureJob` on :func:`cordriver.runner.run_shards`: every
    input is turned into features in a worker (part files and shard manifests under
    ``output/.parts-<key>/``, kept when a run is interrupted and reused by the next one with
    the same key); a worker that dies loses only the inputs it had in flight (reported
    failed), the others go on; then the parts are merged, in ``(scene_id, identity)`` order,
    into one ``.npy`` per field, and the manifest is written last.

    An input that failed (unreadable, an error, a lost worker) is listed in the manifest's
    ``failed`` (and ``skipped``) entries and **tried again by the next build** with the same
    key: the scenes already in the cache are kept, the retried ones that now succeed are
    merged in, and the result is byte for byte the cache a build without the failure gives.
    A build finds nothing to do only in a complete cache.

    Args:
        inputs: see :func:`resolve_inputs` (or already resolved :class:`SceneInput` items).
        output: the cache folder.
        config: feature sizes and ranges. noise: perception noise on the inputs (off).
        corridors: where the corridor targets come from (none by default).
        full_future_only: keep only keyframes with a full logged future.
        workers: processes of the default :class:`~cordriver.runner.LocalExecutor`; 1 builds
            in this process (ignored when ``executor`` is given).
        executor: where the inputs are built instead: an executor of :mod:`cordriver.runner`
            (``LocalExecutor``, ``RayExecutor``; its workers must see ``output``).
        overwrite: replace a cache with another key in ``output``.
        strict: raise on the first input that fails instead of skipping it (the bad-input
            policy of :func:`cordriver.sources.read_inputs`).
        progress: ``progress(None, done, total)`` once, then ``progress(report, done, total)``.

    Returns:
        :class:`CacheSummary` (``reports``: the inputs tried in this call).

    Raises:
        InputError: ``output`` holds a cache with another key (and not ``overwrite``), or
            ``workers < 1``; SourceReadError: with ``strict``, the first input that failed;
            CordriverError: every input failed.
    """
    from cordriver.runner import LocalExecutor, run_shards

    wall0 = time.perf_counter()
    if workers < 1:
        raise InputError(f"build_cache: workers must be >= 1, got {workers}")
    output = Path(output)
    items = list(inputs) if not isinstance(inputs, (str, os.PathLike, Scene)) else [inputs]
    jobs = items if items and all(isinstance(i, SceneInput) for i in items) else resolve_inputs(items)
    if not jobs:
        raise InputError("build_cache: no inputs")
    labels = {j.identity: j.label for j in jobs}
    key = cache_key([j.identity for j in jobs], config, noise, corridors.identity(), full_future_only)
    old: dict = {}
    if (output / MANIFEST).exists():
        try:
            old = read_manifest(output)
        except SourceReadError:
            old = {}
        if old.get("key") != key and not overwrite:
            raise InputError(
                f"{output} holds a feature cache with another key ({old.get('key', '?')[:12]}...); "
                "pass overwrite=True (--overwrite) to replace it"
            )
    extending = old.get("key") == key
    kept_before = {s["identity"] for s in old.get("scenes", [])} if extending else set()
    duplicates = _duplicate_identities(old, jobs) if extending else set()
    holes = {j.identity for j in jobs} - kept_before - duplicates  # failed before (or never built)
    # a retry builds the holes and the duplicates again (which duplicate is kept may change)
    todo = [j for j in jobs if j.identity not in kept_before]
    if extending and not holes:
        skipped = tuple(JobReport(r["input"], error=r["reason"]) for r in old.get("skipped", []))
        if strict and skipped:
            raise SourceReadError(skipped[0].input, skipped[0].error)
        return CacheSummary(str(output), key, True, len(old["scenes"]), old["num_samples"], skipped, 0.0)

    output.mkdir(parents=True, exist_ok=True)
    parts_dir = output / f".parts-{key[:16]}"
    parts_dir.mkdir(exist_ok=True)
    spec = _BuildSpec(config, noise, corridors, full_future_only, str(parts_dir))
    _annotations(corridors)  # load once before forking
    from cordriver.model._polyline_kernels import clip_runs  # noqa: F401 - compiled before forking

    built_before = {j.identity for j in todo if _part_path(parts_dir, j.identity).exists()}
    total = len(jobs)
    done = total - len(todo) + len(built_before)
    if progress:
        progress(None, done, total)
    reports: list[JobReport] = []
    errors: dict[str, str] = {}
    for rep in run_shards(
        FeatureJob(spec, key),
        todo,
        parts_dir,
        executor or LocalExecutor(workers),
        skip_keys=built_before,
    ):
        if rep.skipped:
            continue
        report = JobReport(
            labels.get(rep.input, rep.input),
            rep.scene_id,
            rep.num_samples,
            rep.error,
            rep.timings_s.get("build", 0.0),
        )
        reports.append(report)
        done += 1
        if report.error:
            errors[rep.input] = report.error
            if strict:
                raise SourceReadError(report.input, report.error)
            logger.warning("skipping %s: %s", report.input, report.error)
        if progress:
            progress(report, done, total)

    pieces = _old_pieces(old, labels) if extending else []
    new_parts = 0
    for job in todo:
        path = _part_path(parts_dir, job.identity)
        if path.exists():
            with np.load(path) as z:
                meta = json.loads(str(z["meta"]))
                pieces.append(
                    _Piece(
                        meta["scene_id"],
                        job.identity,
                        job.label,
                        len(z["sample_id"]),
                        path,
                        source=meta.get("source", ""),
                    )
                )
            errors.pop(job.identity, None)  # written (a worker lost after its part was complete)
            new_parts += job.identity in holes or not extending
        elif job.identity not in errors:
            errors[job.identity] = "not built (interrupted?)"
    if not pieces:
        raise CordriverError(f"build_cache: every input failed ({len(reports)} reports)")
    if extending and not new_parts:  # nothing new: the cache on disk is still the right one
        shutil.rmtree(parts_dir, ignore_errors=True)
        return CacheSummary(
            str(output),
            key,
            True,
            len(old["scenes"]),
            old["num_samples"],
            tuple(reports),
            time.perf_counter() - wall0,
        )
    pieces.sort(key=lambda p: (p.scene_id, p.identity))
    kept, seen_ids, skipped = [], {}, []
    for p in pieces:
        if p.scene_id in seen_ids:
            reason = f"{DUPLICATE_PREFIX} {p.scene_id!r}, kept {seen_ids[p.scene_id]}"
            if p.part is not None:
                reports.append(JobReport(p.label, p.scene_id, error=reason))
            logger.warning("skipping %s: duplicate scene id %s", p.label, p.scene_id)
            skipped.append({"input": p.label, "identity": p.identity, "reason": reason})
            continue
        seen_ids[p.scene_id] = p.label
        kept.append(p)
    failed = [{"input": labels[i], "identity": i, "reason": r} for i, r in errors.items()]
    skipped += failed
    num = sum(p.num_samples for p in kept)
    tmp_dir = output / f".tmp-{key[:16]}"
    shutil.rmtree(tmp_dir, ignore_errors=True)
    tmp_dir.mkdir()
    old_arrays = (
        {name: np.load(output / f"{name}.npy", mmap_mode="r") for name in [*FIELDS, "sample_id"]}
        if extending and any(p.part is None for p in kept)
        else {}
    )
    outs = {
        name: np.lib.format.open_memmap(
            tmp_dir / f"{name}.npy", mode="w+", dtype=spec_.dtype, shape=field_shape(name, num, config)
        )
        for name, spec_ in FIELDS.items()
    }
    ids: list[str] = []
    scenes_meta = []
    row = 0
    for p in kept:
        n = p.num_samples
        if p.part is None:
            for name in FIELDS:
                outs[name][row : row + n] = old_arrays[name][p.first : p.first + n]
            ids.extend(str(s) for s in old_arrays["sample_id"][p.first : p.first + n])
        else:
            with np.load(p.part) as z:
                for name in FIELDS:
                    outs[name][row : row + n] = z[name]
                ids.extend(str(s) for s in z["sample_id"])
        scenes_meta.append(
            {
                "scene_id": p.scene_id,
                "input": p.label,
                "identity": p.identity,
                "source": p.source,
                "first": row,
                "num_samples": n,
            }
        )
        row += n
    for arr in outs.values():
        arr.flush()
    del outs, old_arrays
    np.save(tmp_dir / "sample_id.npy", np.array(ids, dtype=str))
    manifest = {
        "format": CACHE_FORMAT,
        "format_version": CACHE_FORMAT_VERSION,
        "key": key,
        "cordriver_version": __version__,
        "feature_config": config.to_dict(),
        "noise": noise.to_dict(),
        "corridors": {"mode": corridors.mode, "identity": corridors.identity()},
        "full_future_only": bool(full_future_only),
        "num_samples": num,
        "scenes": scenes_meta,
        "complete": not failed,
        "failed": sorted(failed, key=lambda r: (r["input"], r["identity"])),
        "skipped": sorted(skipped, key=lambda r: (r["input"], r["identity"])),
        "fields": {
            name: {"dtype": s.dtype, "shape": list(field_shape(name, num, config))}
            for name, s in FIELDS.items()
        },
    }
    (output / MANIFEST).unlink(missing_ok=True)  # an old cache is invalid from here on
    for f in tmp_dir.iterdir():
        os.replace(f, output / f.name)
    tmp_dir.rmdir()
    atomic_write_text(output / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    shutil.rmtree(parts_dir, ignore_errors=True)
    return CacheSummary(str(output), key, False, len(kept), num, tuple(reports), time.perf_counter() - wall0)


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


class FeatureDataset(torch.utils.data.Dataset):
    """The samples of a feature cache as a map-style torch Dataset.

    ``dataset[i]`` is a one-sample :class:`FeatureBatch`; ``dataset.__getitems__(indices)``
    (which ``DataLoader`` calls with a batch sampler) reads a whole batch with one
    fancy-index per field, and :meth:`collate` is the matching ``collate_fn``::

        ds = FeatureDataset("cache/")
        loader = DataLoader(ds, batch_size=64, shuffle=True, collate_fn=FeatureDataset.collate)
        batch = next(iter(loader))  # FeatureBatch, B = 64

    Args:
        path: the cache folder (written by :func:`build_cache` / ``cordriver features build``).
        indices: the samples of the cache this dataset exposes (default all), e.g. a split
            from :func:`split_indices`.
        mmap: memory-map the arrays (default); False reads them into memory.
        expected_key: raise if the cache's key differs (a stale cache).

    Raises:
        SourceReadError: no cache, another format version, or a key mismatch.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        indices: Sequence[int] | np.ndarray | None = None,
        *,
        mmap: bool = True,
        expected_key: str | None = None,
    ) -> None:
        self.path = Path(path)
        self.manifest = read_manifest(self.path)
        if expected_key is not None and self.manifest["key"] != expected_key:
            raise SourceReadError(
                self.path, f"cache key {self.manifest['key'][:12]}... is not {expected_key[:12]}..."
            )
        self.config = FeatureConfig.from_dict(self.manifest["feature_config"])
        mode = "r" if mmap else None
        try:
            self.arrays = {name: np.load(self.path / f"{name}.npy", mmap_mode=mode) for name in FIELDS}
            self._ids = np.load(self.path / "sample_id.npy")
        except (OSError, ValueError) as exc:
            raise SourceReadError(self.path, f"unreadable cache field ({exc})") from None
        n = int(self.manifest["num_samples"])
        for name, arr in self.arrays.items():
            if arr.shape[:1] != (n,):
                raise SourceReadError(self.path, f"{name}.npy has {arr.shape[0]} rows, manifest says {n}")
        self.indices = np.arange(n) if indices is None else np.asarray(indices, np.int64)
        if len(self.indices) and (self.indices.min() < 0 or self.indices.max() >= n):
            raise InputError(f"FeatureDataset: indices outside [0, {n})")

    @property
    def key(self) -> str:
        return self.manifest["key"]

    @property
    def num_cached(self) -> int:
        """Samples in the whole cache (``len(self)`` counts this dataset's indices)."""
        return int(self.manifest["num_samples"])

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def sample_ids(self) -> list[str]:
        return [str(s) for s in self._ids[self.indices]]

    def scene_ids(self) -> np.ndarray:
        """``(len(self),)`` scene id of every sample of this dataset."""
        per_row = np.empty(self.num_cached, dtype=object)
        for s in self.manifest["scenes"]:
            per_row[s["first"] : s["first"] + s["num_samples"]] = s["scene_id"]
        return per_row[self.indices]

    def sources(self) -> np.ndarray:
        """``(len(self),)`` data source (``Scene.source``) of every sample; ``""`` for the scenes
        of a cache built before the source was recorded."""
        per_row = np.empty(self.num_cached, dtype=object)
        for s in self.manifest["scenes"]:
            per_row[s["first"] : s["first"] + s["num_samples"]] = s.get("source", "")
        return per_row[self.indices]

    def samples_by_source(self) -> dict[str, int]:
        """The number of samples of each data source, sorted by source name."""
        names, counts = np.unique(self.sources().astype(str), return_counts=True)
        return {str(k): int(v) for k, v in zip(names, counts, strict=True)}

    def subset(self, indices: Sequence[int] | np.ndarray) -> FeatureDataset:
        """A dataset of ``self[indices]`` sharing the same memory maps."""
        new = object.__new__(FeatureDataset)
        new.__dict__.update(self.__dict__)
        new.indices = self.indices[np.asarray(indices, np.int64)]
        return new

    def batch(self, positions: Sequence[int] | np.ndarray) -> FeatureBatch:
        """The samples at ``positions`` (of this dataset) as one :class:`FeatureBatch`."""
        rows = self.indices[np.asarray(positions, np.int64)]
        arrays = {name: arr[rows] for name, arr in self.arrays.items()}  # one copy per field
        return FeatureBatch.from_arrays(arrays, [str(s) for s in self._ids[rows]])

    def __getitem__(self, i: int) -> FeatureBatch:
        return self.batch([int(i)])

    def __getitems__(self, positions: list[int]) -> FeatureBatch:
        return self.batch(positions)

    @staticmethod
    def collate(items: FeatureBatch | Sequence[FeatureBatch]) -> FeatureBatch:
        """``collate_fn`` for DataLoader: a batch from ``__getitems__`` as is, else concatenated."""
        if isinstance(items, FeatureBatch):
            return items
        return FeatureBatch.concat(list(items))


def open_cache(path: str | os.PathLike, **kwargs) -> FeatureDataset:
    """:class:`FeatureDataset` of a cache folder (same arguments)."""
    return FeatureDataset(path, **kwargs)


# --------------------------------------------------------------------------------------------
# Splits
# --------------------------------------------------------------------------------------------


def split_scenes(
    scene_ids: Iterable[str],
    fractions: Sequence[float] = (0.8, 0.1, 0.1),
    seed: int = 0,
    names: Sequence[str] = ("train", "val", "test"),
) -> dict[str, list[str]]:
    """Seeded scene-level split: the distinct ids, shuffled with ``seed``, cut by ``fractions``.

    Each split gets ``round`` of its share, the last one the rest; with at least as many
    scenes as splits, every split with a positive fraction gets one scene or more. The
    result depends only on the set of ids and the seed (not on their order).

    Raises:
        InputError: fractions negative, not summing to 1, or not one per name.
    """
    fractions = [float(f) for f in fractions]
    if len(fractions) != len(names) or any(f < 0 for f in fractions) or not np.isclose(sum(fractions), 1.0):
        raise InputError(
            f"split_scenes: fractions {fractions} must be >= 0, sum to 1, one per name {list(names)}"
        )
    ids = sorted(set(scene_ids))
    perm = [ids[i] for i in np.random.default_rng(seed).permutation(len(ids))]
    counts = [int(round(f * len(ids))) for f in fractions]
    if len(ids) >= sum(f > 0 for f in fractions):
        for i, f in enumerate(fractions):
            if f > 0 and counts[i] == 0:
                counts[i] = 1
        while sum(counts) > len(ids):
            i = int(np.argmax(counts))
            counts[i] -= 1
    counts[-1] = len(ids) - sum(counts[:-1])
    out, start = {}, 0
    for name, c in zip(names, counts, strict=True):
        out[name] = sorted(perm[start : start + c])
        start += c
    return out


def nuscenes_official_split(scene_ids: Iterable[str]) -> dict[str, list[str]]:
    """The official nuScenes ``train`` / ``val`` / ``test`` membership of scene names (``scene-0061``).

    Ids of no official split (other sources) are left out.
    """
    from cordriver.sources.nuscenes import SCENE_SPLITS

    ids = set(scene_ids)
    return {name: sorted(ids & set(SCENE_SPLITS[name])) for name in ("train", "val", "test")}


def split_indices(dataset: FeatureDataset, splits: dict[str, Sequence[str]]) -> dict[str, np.ndarray]:
    """Positions in ``dataset`` of the samples of each split's scenes."""
    scenes = dataset.scene_ids()
    return {name: np.flatnonzero(np.isin(scenes, list(ids))) for name, ids in splits.items()}


__all__ = [
    "CACHE_FORMAT",
    "CACHE_FORMAT_VERSION",
    "CacheSummary",
    "CorridorSource",
    "FeatureDataset",
    "JobReport",
    "SceneInput",
    "build_cache",
    "cache_key",
    "file_sha256",
    "nuscenes_official_split",
    "open_cache",
    "read_manifest",
    "resolve_inputs",
    "samples_of",
    "scene_fingerprint",
    "split_indices",
    "split_scenes",
]
