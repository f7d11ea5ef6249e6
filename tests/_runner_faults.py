"""Jobs that fail on request, for the executor tests (importable by Ray and spawned workers)."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

from _runner_jobs import EchoJob

from cordriver.jobs.annotate import AnnotationJob
from cordriver.runner import SceneReport, Shard


def _maybe_die(keys: list[str], die_on: tuple[str, ...], once_dir: str) -> None:
    """Exit the worker process on a key of ``die_on``; with ``once_dir``, only the first time."""
    for key in keys:
        if key not in die_on:
            continue
        if once_dir:
            marker = Path(once_dir) / (key.replace("/", "_").replace(":", "_") + ".died")
            if marker.exists():
                continue
            marker.write_text("died here once\n")
        os._exit(3)


@dataclass(frozen=True)
class FlakyEchoJob(EchoJob):
    """:class:`EchoJob` whose worker exits on ``die_once`` keys the first time only."""

    die_once: tuple[str, ...] = ()
    marker_dir: str = ""

    def run_shard(self, shard: Shard, parts_dir: Path) -> list[SceneReport]:
        _maybe_die(shard.keys, self.die_once, self.marker_dir)
        return super().run_shard(shard, parts_dir)


@dataclass(frozen=True)
class FaultyAnnotationJob(AnnotationJob):
    """The real annotation job (same job hash, same parts), with a dead worker or an exception."""

    die_on: tuple[str, ...] = ()
    raise_on: tuple[str, ...] = ()

    def run_shard(self, shard: Shard, parts_dir: Path) -> list[SceneReport]:
        _maybe_die(shard.keys, self.die_on, "")
        if any(k in self.raise_on for k in shard.keys):
            raise RuntimeError(f"injected failure in shard {shard.shard_id}")
        return super().run_shard(shard, parts_dir)


@dataclass(frozen=True)
class SlowEchoJob(EchoJob):
    """:class:`EchoJob` that marks each shard as started (``<key>.started``) and then takes a while."""

    seconds: float = 0.2

    def run_shard(self, shard: Shard, parts_dir: Path) -> list[SceneReport]:
        for key in shard.keys:
            (Path(parts_dir) / f"{key}.started").touch()
        time.sleep(self.seconds)
        return super().run_shard(shard, parts_dir)


@dataclass(frozen=True)
class FlakyRef:
    """A synthetic scene ref (``key`` ``flaky:<seed>``) whose first load fails, later loads work.

    ``mode="raise"``: a :class:`~cordriver.errors.SourceReadError` (a passing read error);
    ``mode="die"``: the worker process exits. ``always``: every load fails. The first failure
    leaves a marker file in ``marker_dir``.
    """

    seed: int
    marker_dir: str
    mode: str = "raise"
    always: bool = False

    @property
    def key(self) -> str:
        return f"flaky:{self.seed}"

    def load(self):
        from cordriver.errors import SourceReadError
        from cordriver.sources.synthetic import generate_scene

        marker = Path(self.marker_dir) / f"flaky-{self.seed}.failed"
        if self.always or not marker.exists():
            marker.write_text("failed here once\n")
            if self.mode == "die":
                os._exit(3)
            raise SourceReadError(self.key, "transient read error (injected)")
        return generate_scene(self.seed)
