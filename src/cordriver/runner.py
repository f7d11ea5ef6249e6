"""Dataset jobs in shards on an executor: atomic per-shard outputs, resume, per-scene reports.

A job (annotation, feature caches, closed-loop evaluation) is described by a
:class:`ShardJob`: a name, a hash of everything that changes its output (the config), and
``run_shard(shard, parts_dir)``, a function of one :class:`Shard` (a few
:class:`~cordriver.sources.SceneRef`) that runs in a worker, writes its outputs atomically
under ``parts_dir`` (names starting with the shard id) and returns one :class:`SceneReport`
per scene. It must be picklable (a frozen dataclass of plain data).

:func:`run_shards` runs a job over scene refs on an :class:`Executor`:

1. refs already done (an ``ok`` entry in a shard manifest of ``parts_dir`` with the same job
   hash, or the caller's ``skip_keys``) are reported as skipped; the same key twice runs once;
2. the others are grouped into shards of ``scenes_per_shard`` consecutive refs; a shard's id
   is a hash of its keys, so a rerun gives the same ids;
3. each shard runs on the executor; after ``run_shard`` returns, the worker writes the
   shard's manifest ``<shard_id>.manifest.json`` (atomically, after the outputs), so a
   manifest means the shard is complete; a shard whose worker dies or whose ``run_shard``
   raises gets an error report for each of its scenes, and the job goes on.

Executors implement one method, ``map_unordered(fn, items)``: results in completion order,
each paired with its item, an exception in ``fn`` returned (not raised) as the result.
:class:`LocalExecutor` is a process pool on this machine (``workers=1`` runs in this
process); :class:`cordriver.runner_ray.RayExecutor` runs the same tasks on a Ray cluster
(optional extra ``cordriver[ray]``). :func:`make_executor` picks one by name.

Example:
    >>> from cordriver.runner import LocalExecutor, run_shards
    >>> reports = list(run_shards(job, refs, "out.parts", LocalExecutor(workers=2)))  # doctest: +SKIP
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import logging
import multiprocessing
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Protocol, TypeVar, runtime_checkable

from cordriver._io import atomic_write_text
from cordriver._version import __version__
from cordriver.errors import InputError
from cordriver.sources import SceneRef

logger = logging.getLogger(__name__)

MANIFEST_FORMAT = "cordriver.shard-manifest"
MANIFEST_VERSION = 1
MANIFEST_SUFFIX = ".manifest.json"
WORKER_DIED = "worker process died while this input was in flight"

T = TypeVar("T")
R = TypeVar("R")


# --------------------------------------------------------------------------------------------
# Job description
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneReport:
    """What happened to one input (a scene ref) in a job.

    Attributes:
        input: the ref's key (a resolved file path, ``scene:<id>``, ...).
        scene_id: the scene's id (``""`` when it could not be read).
        ok: done and written. skipped: already done (resume).
        error: the reason it failed, ``""`` otherwise.
        num_samples: samples (rows) written for the scene.
        status_counts: job-specific counts (the annotation job: rectangles per MER status).
        timings_s: seconds per stage of the job.
        shard_id: the shard it ran in (``""`` when skipped).
    """

    input: str
    scene_id: str = ""
    ok: bool = False
    skipped: bool = False
    error: str = ""
    num_samples: int = 0
    status_counts: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)
    shard_id: str = ""


@dataclass(frozen=True)
class Shard:
    """A few scenes that one worker processes in one go.

    Attributes:
        shard_id: a hash of the keys (stable across runs), used to name the shard's files.
        refs: the scenes, in input order.
    """

    shard_id: str
    refs: tuple[SceneRef, ...]

    @property
    def keys(self) -> list[str]:
        return [r.key for r in self.refs]

    @staticmethod
    def of(refs: Iterable[SceneRef]) -> Shard:
        refs = tuple(refs)
        digest = hashlib.sha256("\n".join(r.key for r in refs).encode()).hexdigest()[:20]
        return Shard(digest, refs)


@runtime_checkable
class ShardJob(Protocol):
    """What :func:`run_shards` needs of a job (see the module docstring)."""

    @property
    def name(self) -> str: ...

    @property
    def job_hash(self) -> str:
        """Changes whenever the outputs would (config, format version); old parts are ignored."""
        ...

    def run_shard(self, shard: Shard, parts_dir: Path) -> list[SceneReport]:
        """Process a shard in a worker; write outputs atomically; one report per ref."""
        ...


@dataclass(frozen=True)
class ShardManifest:
    """The record a finished shard leaves in ``parts_dir`` (``<shard_id>.manifest.json``)."""

    shard_id: str
    job: str
    job_hash: str
    code_version: str
    reports: tuple[SceneReport, ...]

    @property
    def done_keys(self) -> set[str]:
        return {r.input for r in self.reports if r.ok}

    def to_json(self) -> str:
        data = {
            "format": MANIFEST_FORMAT,
            "format_version": MANIFEST_VERSION,
            "shard_id": self.shard_id,
            "job": self.job,
            "job_hash": self.job_hash,
            "code_version": self.code_version,
            "scenes": [asdict(r) for r in self.reports],
        }
        return json.dumps(data, indent=1) + "\n"

    @staticmethod
    def read(path: str | os.PathLike) -> ShardManifest | None:
        """The manifest at ``path``, or None if it is unreadable or not a manifest."""
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
            if data.get("format") != MANIFEST_FORMAT or data.get("format_version") != MANIFEST_VERSION:
                return None
            return ShardManifest(
                data["shard_id"],
                data["job"],
                data["job_hash"],
                data["code_version"],
                tuple(SceneReport(**r) for r in data["scenes"]),
            )
        except (OSError, ValueError, KeyError, TypeError) as exc:
            logger.warning("ignoring unreadable shard manifest %s (%s)", path, exc)
            return None


def manifest_path(parts_dir: str | os.PathLike, shard_id: str) -> Path:
    return Path(parts_dir) / (shard_id + MANIFEST_SUFFIX)


def completed_shards(parts_dir: str | os.PathLike, job_hash: str) -> list[ShardManifest]:
    """Manifests of the shards of ``parts_dir`` finished with ``job_hash``, sorted by shard id."""
    found = []
    for path in sorted(Path(parts_dir).glob("*" + MANIFEST_SUFFIX)):
        manifest = ShardManifest.read(path)
        if manifest is not None and manifest.job_hash == job_hash:
            found.append(manifest)
    return found


def _run_and_record(job: ShardJob, shard: Shard, parts_dir: str) -> list[SceneReport]:
    """The task an executor runs: the job's shard, then its manifest (in the worker)."""
    reports = [replace(r, shard_id=shard.shard_id) for r in job.run_shard(shard, Path(parts_dir))]
    manifest = ShardManifest(shard.shard_id, job.name, job.job_hash, __version__, tuple(reports))
    atomic_write_text(manifest_path(parts_dir, shard.shard_id), manifest.to_json())
    return reports


# --------------------------------------------------------------------------------------------
# Executors
# --------------------------------------------------------------------------------------------


class WorkerLost(RuntimeError):
    """The worker running an item died (killed, out of memory) before it returned."""


@runtime_checkable
class Executor(Protocol):
    """Runs a function over items somewhere; the one thing :func:`run_shards` needs."""

    def map_unordered(
        self, fn: Callable[[T], R], items: Iterable[T]
    ) -> Iterator[tuple[T, R | BaseException]]:
        """``(item, fn(item))`` in completion order; an exception in ``fn`` (or a lost worker,
        :class:`WorkerLost`) is returned as the result. ``items`` is consumed lazily."""
        ...


class LocalExecutor:
    """Processes on this machine (``concurrent.futures``); ``workers=1`` runs in this process.

    Args:
        workers: worker processes.
        start_method: ``"fork"`` (default on Linux: workers share the parent's imported
            modules and compiled kernels), ``"spawn"`` or ``"forkserver"`` (functions and
            items must then be importable and picklable).
        max_in_flight: items submitted at a time (default ``2 * workers``), so a lazy
            stream of items is never held in memory at once.

    A worker that dies breaks a process pool: the items in flight are returned as
    :class:`WorkerLost` and a new pool takes the remaining items.
    """

    def __init__(self, workers: int = 1, start_method: str | None = None, max_in_flight: int | None = None):
        if workers < 1:
            raise InputError(f"LocalExecutor: workers must be >= 1, got {workers}")
        if start_method is None:
            start_method = "fork" if sys.platform.startswith("linux") else "spawn"
        if start_method not in multiprocessing.get_all_start_methods():
            raise InputError(
                f"LocalExecutor: start_method {start_method!r} is not available here "
                f"({multiprocessing.get_all_start_methods()})"
            )
        self.workers = workers
        self.start_method = start_method
        self.max_in_flight = max_in_flight or 2 * workers

    def __repr__(self) -> str:
        return f"LocalExecutor(workers={self.workers}, start_method={self.start_method!r})"

    def map_unordered(
        self, fn: Callable[[T], R], items: Iterable[T]
    ) -> Iterator[tuple[T, R | BaseException]]:
        if self.workers == 1:
            for item in items:
                try:
                    yield item, fn(item)
                except Exception as exc:  # noqa: BLE001 - returned to the caller, per the protocol
                    logger.exception("task failed")
                    yield item, exc
            return
        yield from self._pool_map(fn, iter(items))

    def _new_pool(self) -> cf.ProcessPoolExecutor:
        ctx = multiprocessing.get_context(self.start_method)
        return cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx)

    def _pool_map(self, fn, items: Iterator) -> Iterator[tuple]:
        pool = self._new_pool()
        pending: dict[cf.Future, object] = {}
        exhausted = False
        try:
            while True:
                while not exhausted and len(pending) < self.max_in_flight:
                    item = next(items, _END)
                    if item is _END:
                        exhausted = True
                    else:
                        pending[pool.submit(fn, item)] = item
                if not pending:
                    break
                finished, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                broken = False
                for fut in finished:
                    item = pending.pop(fut)
                    try:
                        yield item, fut.result()
                    except cf.process.BrokenProcessPool:
                        broken = True
                        yield item, WorkerLost(WORKER_DIED)
                    except Exception as exc:  # noqa: BLE001 - returned to the caller, per the protocol
                        yield item, exc
                if broken:  # a dead worker breaks the pool: return what was in flight, go on with a new one
                    for item in pending.values():
                        yield item, WorkerLost(WORKER_DIED)
                    pending.clear()
                    pool.shutdown(wait=False, cancel_futures=True)
                    pool = self._new_pool()
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


_END = object()

EXECUTORS = ("local", "ray")


def make_executor(name: str = "local", workers: int | None = None, *, address: str | None = None, **options):
    """The executor called ``name``: ``"local"`` (:class:`LocalExecutor`, ``workers`` processes,
    default 1) or ``"ray"`` (:class:`cordriver.runner_ray.RayExecutor`: a Ray instance started
    here with ``workers`` CPUs, default all cores, or the cluster at ``address``; ``options``
    go to it).

    Raises:
        InputError: an unknown name, ``address`` without ``"ray"``, or Ray not installed.
    """
    if name == "local":
        if address is not None:
            raise InputError(f"make_executor: address={address!r} needs the ray executor")
        if options:
            raise InputError(f"make_executor: {sorted(options)} are options of the ray executor")
        return LocalExecutor(1 if workers is None else workers)
    if name == "ray":
        from cordriver.runner_ray import RayExecutor

        return RayExecutor(address, workers, **options)
    raise InputError(f"make_executor: unknown executor {name!r}; expected one of {EXECUTORS}")


# --------------------------------------------------------------------------------------------
# Running a job
# --------------------------------------------------------------------------------------------


def _shard_task(args: tuple[ShardJob, Shard, str]) -> list[SceneReport]:
    job, shard, parts_dir = args
    return _run_and_record(job, shard, parts_dir)


def run_shards(
    job: ShardJob,
    refs: Iterable[SceneRef],
    parts_dir: str | os.PathLike,
    executor: Executor | None = None,
    *,
    scenes_per_shard: int = 1,
    skip_keys: Iterable[str] = (),
) -> Iterator[SceneReport]:
    """Run ``job`` over ``refs``; yield one :class:`SceneReport` per distinct input.

    Skipped inputs are reported as they come; finished ones in the executor's completion
    order. ``refs`` is consumed lazily. See the module docstring for resume and failures.

    Args:
        job: the job description.
        refs: the scenes, e.g. from :func:`cordriver.sources.expand_inputs`.
        parts_dir: where shard outputs and manifests go (created if missing).
        executor: default ``LocalExecutor(workers=1)``.
        scenes_per_shard: consecutive not-yet-done refs per shard (1: a shard per scene).
        skip_keys: keys done elsewhere (for example already in a merged output).
    """
    if scenes_per_shard < 1:
        raise InputError(f"run_shards: scenes_per_shard must be >= 1, got {scenes_per_shard}")
    executor = executor or LocalExecutor(1)
    parts_dir = Path(parts_dir).absolute()  # workers elsewhere (Ray) resolve paths in their own cwd
    parts_dir.mkdir(parents=True, exist_ok=True)
    done = set(skip_keys)
    for manifest in completed_shards(parts_dir, job.job_hash):
        done |= manifest.done_keys
    skipped: list[SceneReport] = []

    def shards() -> Iterator[tuple[ShardJob, Shard, str]]:
        seen: set[str] = set()
        group: list[SceneRef] = []
        for ref in refs:
            key = ref.key
            if key in seen:  # the same input twice runs once
                continue
            seen.add(key)
            if key in done:
                skipped.append(SceneReport(key, skipped=True))
                continue
            group.append(ref)
            if len(group) == scenes_per_shard:
                yield job, Shard.of(group), str(parts_dir)
                group = []
        if group:
            yield job, Shard.of(group), str(parts_dir)

    def drain() -> Iterator[SceneReport]:
        while skipped:
            yield skipped.pop(0)

    for (_, shard, _), result in executor.map_unordered(_shard_task, shards()):
        yield from drain()
        if isinstance(result, BaseException):
            reason = str(result) if isinstance(result, WorkerLost) else f"{type(result).__name__}: {result}"
            for key in shard.keys:
                yield SceneReport(key, error=reason, shard_id=shard.shard_id)
        else:
            yield from result
    yield from drain()


__all__ = [
    "EXECUTORS",
    "MANIFEST_FORMAT",
    "Executor",
    "LocalExecutor",
    "SceneReport",
    "Shard",
    "ShardJob",
    "ShardManifest",
    "WorkerLost",
    "completed_shards",
    "make_executor",
    "manifest_path",
    "run_shards",
]
