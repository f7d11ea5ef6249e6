"""A small job for the runner tests (importable by spawned worker processes)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from cordriver.errors import SourceReadError
from cordriver.runner import SceneReport, Shard


@dataclass(frozen=True)
class KeyRef:
    """A scene ref that is only a key (the test job never loads scenes)."""

    name: str

    @property
    def key(self) -> str:
        return self.name

    def load(self):
        raise SourceReadError(self.name, "not a scene")


@dataclass(frozen=True)
class EchoJob:
    """Writes the shard's keys to ``<shard_id>.txt``; fails, raises or kills its worker on request."""

    name: str = "echo"
    job_hash: str = "echo-1"
    fail: tuple[str, ...] = ()  # reported as failed scenes
    raise_on: tuple[str, ...] = ()  # run_shard raises
    die_on: tuple[str, ...] = ()  # the worker process exits

    def run_shard(self, shard: Shard, parts_dir: Path) -> list[SceneReport]:
        if any(k in self.die_on for k in shard.keys):
            os._exit(3)
        if any(k in self.raise_on for k in shard.keys):
            raise RuntimeError(f"broken shard {shard.shard_id}")
        ok = [k for k in shard.keys if k not in self.fail]
        (Path(parts_dir) / f"{shard.shard_id}.txt").write_text("\n".join(ok))
        return [
            SceneReport(
                k, k.upper(), ok=k not in self.fail, error="bad" if k in self.fail else "", num_samples=len(k)
            )
            for k in shard.keys
        ]
