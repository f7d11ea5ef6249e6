"""Scene refs for the closed-loop job tests (importable by forked, spawned and Ray workers)."""

from __future__ import annotations

import os
from dataclasses import dataclass

from cordriver.sources.synthetic import SyntheticConfig, generate_scene

SHORT = SyntheticConfig(duration_s=8.0)  # 81 steps: a few PDMS samples, fast to simulate


@dataclass(frozen=True)
class WorkerOnlyRef:
    """A synthetic scene that only a worker process can open: loading it in ``driver_pid`` fails."""

    seed: int
    driver_pid: int

    @property
    def key(self) -> str:
        return f"worker-only:{self.seed:03d}"

    def load(self):
        if os.getpid() == self.driver_pid:
            raise RuntimeError("the driver loaded a scene")
        return generate_scene(self.seed, SHORT)
