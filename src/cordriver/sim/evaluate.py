"""A closed-loop evaluation job: scenes in, per-scenario scores and per-sample PDMS out.

:func:`evaluate_scenes` is the unit of work that the CLI runs in a process pool (and that a
distributed executor can run per shard): it builds each scene's world once, simulates the
scenes in batches for every agent mode, scores them, and computes the PDMS of the
non-reactive samples. Everything it returns is plain data (picklable, JSON-ready).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from cordriver.scene import Scene
from cordriver.sim.config import (
    BENCH2DRIVE,
    NAVSIM,
    NUPLAN,
    DrivingScoreConfig,
    NuPlanMetricsConfig,
    PDMSConfig,
    SimConfig,
)
from cordriver.sim.driving_score import DrivingScore, driving_score
from cordriver.sim.navsim import PDMSResult, pdm_scores
from cordriver.sim.nuplan import NuPlanScores, nuplan_scores
from cordriver.sim.planner import Planner
from cordriver.sim.planners import make_planner
from cordriver.sim.rollout import simulate
from cordriver.sim.waymax import waymax_metrics
from cordriver.sim.world import SceneWorld


@dataclass(frozen=True)
class ScenarioResult:
    """One scene under one agent mode."""

    scene_id: str
    source: str
    agents: str
    duration_s: float
    nuplan: NuPlanScores
    waymax: dict
    driving: DrivingScore | None = None

    def to_dict(self) -> dict:
        return {
            "scene_id": self.scene_id,
            "source": self.source,
            "agents": self.agents,
            "duration_s": self.duration_s,
            "nuplan": self.nuplan.to_dict(),
            "waymax": self.waymax,
            "driving": None if self.driving is None else self.driving.to_dict(),
        }


@dataclass(frozen=True)
class EvaluationJob:
    """What to run on each scene.

    Attributes:
        planner: a planner name (:data:`~cordriver.sim.planners.PLANNER_NAMES`) or a factory
            ``() -> Planner`` (module-level, so that a process pool can pickle it).
        agents: the agent modes, ``"log"`` (CLS-NR) and / or ``"idm"`` (CLS-R).
        sim: the simulation config (its ``agents`` is replaced by each mode).
        metrics: nuPlan score settings; pdms: NAVSIM settings, or ``None`` to skip PDMS;
        driving: Bench2Drive's driving-score settings.
        batch_size: scenes simulated together.
    """

    planner: str | Callable[[], Planner] = "idm"
    agents: tuple[str, ...] = ("log",)
    sim: SimConfig = field(default_factory=SimConfig)
    metrics: NuPlanMetricsConfig = NUPLAN
    pdms: PDMSConfig | None = NAVSIM
    batch_size: int = 8
    driving: DrivingScoreConfig = BENCH2DRIVE

    def make_planner(self) -> Planner:
        return make_planner(self.planner) if isinstance(self.planner, str) else self.planner()


@dataclass
class EvaluationOutput:
    """What :func:`evaluate_scenes` returns.

    ``failures``: one ``{"agents": mode, "scenes": [ids], "reason": "Type: message"}`` per
    batch whose simulation or scoring raised; the other modes and batches are kept.
    """

    scenarios: list[ScenarioResult]
    pdms: list[PDMSResult]
    timings_s: dict = field(default_factory=dict)
    simulated_s: float = 0.0
    failures: list[dict] = field(default_factory=list)


def evaluate_scenes(scenes: Sequence[Scene], job: EvaluationJob) -> EvaluationOutput:
    """Simulate and score ``scenes`` under every agent mode of ``job``.

    A batch that fails under one agent mode (any exception of the simulation or the scores)
    is recorded in ``failures`` with its reason; the results of the other modes and batches
    (and the PDMS) are kept.
    """
    t0 = time.perf_counter()
    worlds = [SceneWorld(s) for s in scenes]
    timings = {"world": time.perf_counter() - t0, "simulate": 0.0, "score": 0.0, "pdms": 0.0}
    planner = job.make_planner()
    out: list[ScenarioResult] = []
    failures: list[dict] = []
    simulated = 0.0
    for mode in job.agents:
        config = dataclasses.replace(job.sim, agents=mode)
        for i in range(0, len(worlds), max(1, job.batch_size)):
            batch = worlds[i : i + job.batch_size]
            by_dt: dict[float, list[SceneWorld]] = {}
            for w in batch:
                by_dt.setdefault(round(w.dt_s, 9), []).append(w)
            for group in by_dt.values():
                t1 = time.perf_counter()
                try:
                    rollouts = simulate(group, planner, config)
                    t2 = time.perf_counter()
                    results = [
                        ScenarioResult(
                            w.scene.scene_id,
                            w.scene.source,
                            mode,
                            r.duration_s,
                            nuplan_scores(r, w, job.metrics),
                            waymax_metrics(r, w).summary(),
                            driving_score(r, w, job.driving),
                        )
                        for w, r in zip(group, rollouts, strict=True)
                    ]
                except Exception as exc:  # noqa: BLE001 - kept as data: the other modes' results survive
                    failures.append(
                        {
                            "agents": mode,
                            "scenes": [w.scene.scene_id for w in group],
                            "reason": f"{type(exc).__name__}: {exc}",
                        }
                    )
                    continue
                out += results
                simulated += sum(r.duration_s for r in rollouts)
                timings["simulate"] += t2 - t1
                timings["score"] += time.perf_counter() - t2
    pdms: list[PDMSResult] = []
    if job.pdms is not None:
        t3 = time.perf_counter()
        pdms = pdm_scores(worlds, planner, job.pdms, job.sim.lqr, job.metrics)
        timings["pdms"] = time.perf_counter() - t3
    order = {w.scene.scene_id: k for k, w in enumerate(worlds)}
    out.sort(key=lambda r: (job.agents.index(r.agents), order[r.scene_id]))
    return EvaluationOutput(out, pdms, timings, simulated, failures)


__all__ = ["EvaluationJob", "EvaluationOutput", "ScenarioResult", "evaluate_scenes"]
