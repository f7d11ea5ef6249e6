"""``cordriver closedloop --data INPUT... --planner NAME --agents log|idm [--workers N] -o report/``.

Simulates every scene in closed loop by log replay with the chosen planner, once per agent
mode (``log``: non-reactive, CLS-NR; ``idm``: reactive, CLS-R), scores it with nuPlan's
closed-loop score and every sub-score and with Bench2Drive's driving score and success
(DS / SR), computes NAVSIM's PDMS on the non-reactive samples,
and writes into the output folder:

* ``closedloop.txt``: the per-scenario table and the aggregate scores with bootstrap 95 %
  intervals (also printed);
* ``closedloop.json``: the same, every collision and comfort check, the Waymax-style extras,
  each PDMS sample, the configs, versions and timings;
* ``animations/SCENE_AGENTS.gif``: the first ``--animate`` scenarios (or ``--animate-scenes``);
* ``scenarios.parquet`` (a row per scene and agent mode), ``pdms.parquet`` (a row per PDMS
  sample) and ``closedloop.summary.json``: the merged results (:mod:`cordriver.jobs.closedloop`);
* ``parts/``: each shard's Parquet results and manifest, written by the workers as shards
  finish: after a killed run, ``--resume`` simulates only the scenes not yet done.

The scenes are read in the workers (the command itself reads only the scenes it animates), so
``--executor ray`` ships scene references, not scenes.

Data inputs that cannot be read are skipped with a warning and counted (``skipped_inputs`` in
the JSON); ``--strict`` stops at the first one.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from pathlib import Path

from cordriver.cli._common import (
    add_data_arguments,
    add_overwrite_argument,
    add_quiet_argument,
    add_source_argument,
    add_strict_argument,
    add_threads_argument,
    add_workers_argument,
    apply_threads,
    data_inputs,
    err,
    format_table,
    report_error,
    source_of,
)
from cordriver.cli._output import check_output
from cordriver.cli._runner import JobProgress, add_executor_arguments, close_executor, executor_from_args
from cordriver.errors import CordriverError, InputError

MODES = {"log": "CLS-NR", "idm": "CLS-R"}
# What a report writes in its folder (the output policy checks these; --resume keeps parts/).
REPORT_ENTRIES = (
    "closedloop.json",
    "closedloop.txt",
    "scenarios.parquet",
    "pdms.parquet",
    "closedloop.summary.json",
    "parts",
    "animations",
)
DS_MODES = {"log": ("DS-NR", "SR-NR"), "idm": ("DS-R", "SR-R")}  # Bench2Drive's driving score, success rate


def _fmt(x: float, digits: int = 3) -> str:
    return f"{x:.{digits}f}"


def _speed(ratio: float) -> str:
    """A real-time factor with three significant digits (``0.253x``, ``45.2x``, ``512x``)."""
    return f"{ratio:.0f}x" if ratio >= 1000 else f"{ratio:.3g}x"


def _process_age_s(fallback_s: float) -> float:
    """Seconds since this process started (Linux ``/proc``), else ``fallback_s``."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = float(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        import os

        age = uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return fallback_s
    return max(age, fallback_s)


def _versions() -> dict:
    import numpy
    import scipy
    import torch

    from cordriver import __version__

    return {
        "cordriver": __version__,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "torch": torch.__version__,
    }


class CheckpointPlanner:
    """A picklable factory of the closed-loop planner of a ``cordriver train`` checkpoint."""

    def __init__(self, path: str, mode: str, device: str = "cpu", fallback: str = "reference") -> None:
        self.path, self.mode, self.device, self.fallback = path, mode, device, fallback

    @property
    def identity(self) -> str:
        """The checkpoint file, its size and modification time (the closed-loop job hash uses it)."""
        st = Path(self.path).stat()
        return f"checkpoint:{Path(self.path).resolve()}:{st.st_size}:{st.st_mtime_ns}:{self.mode}:{self.fallback}"

    def __call__(self):
        from cordriver.errors import SourceReadError
        from cordriver.sim.learned import LearnedPlanner
        from cordriver.training import load_planner_checkpoint

        try:
            module = load_planner_checkpoint(self.path, map_location=self.device)
        except CordriverError:
            raise
        except Exception as exc:  # noqa: BLE001 - torch / lightning raise many kinds on a bad file
            raise SourceReadError(
                self.path, f"not a readable checkpoint ({type(exc).__name__}: {exc})"
            ) from None
        return LearnedPlanner(
            module.model,
            module.feature_config,
            self.mode,
            self.device,
            name=Path(self.path).stem,
            layer=getattr(module, "qp", None),
            fallback=self.fallback,
        )


def _planner_factory(name: str, mode: str | None, device: str = "cpu", fallback: str = "reference"):
    from cordriver.sim.learned import LEARNED_MODES
    from cordriver.sim.planners import PLANNER_NAMES

    if name in PLANNER_NAMES:
        if mode is not None:
            raise InputError(f"--mode is for checkpoints; {name!r} is a built-in planner")
        return name
    if Path(name).is_file():
        mode = mode or "reference"
        if mode not in LEARNED_MODES:
            raise InputError(f"--mode {mode}: choose from {', '.join(LEARNED_MODES)}")
        factory = CheckpointPlanner(name, mode, device, fallback)
        factory()  # fail here, with the reason, rather than in every worker
        return factory
    raise InputError(f"unknown planner {name!r}; choose from {', '.join(PLANNER_NAMES)} or a checkpoint file")


def _scenario_rows(scenarios, pdms_by_scene) -> list[list[str]]:
    rows = []
    for r in scenarios:
        s = r.nuplan
        p = pdms_by_scene.get(r.scene_id)
        rows.append(
            [
                r.scene_id,
                r.agents,
                _fmt(s.score),
                _fmt(s.no_at_fault_collisions, 2),
                _fmt(s.drivable_area_compliance, 2),
                _fmt(s.driving_direction_compliance, 2),
                _fmt(s.making_progress, 2),
                _fmt(s.progress, 2),
                _fmt(s.ttc_within_bound, 2),
                _fmt(s.speed_limit_compliance, 2),
                _fmt(s.comfort, 2),
                str(s.num_at_fault),
                f"{s.ego_progress_m:.0f}/{s.expert_progress_m:.0f}",
                "-" if p is None or r.agents != "log" else _fmt(p),
                "-" if r.driving is None else _fmt(r.driving.score),
                "-" if r.driving is None else ("yes" if r.driving.success else "no"),
            ]
        )
    return rows


def run(args) -> int:
    import numpy as np

    from cordriver.sim.config import NAVSIM, NUPLAN, PDMSConfig, SimConfig
    from cordriver.sim.driving_score import DrivingScore
    from cordriver.sim.evaluate import EvaluationJob
    from cordriver.sim.navsim import PDMSResult
    from cordriver.sim.nuplan import NuPlanScores
    from cordriver.sim.report import aggregate
    from cordriver.sources import expand_inputs

    t_start = time.perf_counter()
    data = data_inputs(args)
    check_output(
        args.output,
        kind="folder",
        entries=REPORT_ENTRIES,
        inputs=[*data, args.planner if Path(args.planner).is_file() else None],
        overwrite=args.overwrite,
        resume=args.resume,
        resume_flag="--resume",
    )
    apply_threads(args)
    try:
        planner = _planner_factory(args.planner, args.mode, args.device, args.fallback)
    except InputError as exc:  # an unknown planner, --mode with a built-in one: usage (a bad file: 1)
        report_error(exc)
        return 2
    try:
        agents = tuple(dict.fromkeys(args.agents))
        sim = SimConfig(agents=agents[0], tracker=args.tracker, max_duration_s=args.max_duration)
        metrics = dataclasses.replace(NUPLAN, speed_limit_mps=args.speed_limit)
        pdms: PDMSConfig | None = None if args.no_pdms else NAVSIM
        job = EvaluationJob(planner, agents, sim, metrics, pdms, args.batch_size)
        refs = expand_inputs(data, source=source_of(args))  # reads no scene: the workers do
        executor = executor_from_args(args)  # local processes (1: this process) or Ray
    except CordriverError as exc:
        report_error(exc)
        return 1
    out_dir = Path(args.output)
    out_dir.mkdir(parents=True, exist_ok=True)

    from cordriver.errors import SourceReadError
    from cordriver.jobs.closedloop import UNREADABLE, ClosedLoopJob, evaluate_to_files

    workers = max(1, args.workers or 1)
    bar = JobProgress(f"closedloop {args.planner}", quiet=args.quiet)
    total = len(dict.fromkeys(r.key for r in refs))
    skipped: list[dict] = []
    done = 0

    def progress(report) -> None:
        nonlocal done
        bar(report, done, total)
        done += 1
        if report.status_counts.get(UNREADABLE):
            if args.strict:
                raise SourceReadError(report.input, report.error)
            skipped.append({"input": report.input, "reason": report.error})

    try:
        res = evaluate_to_files(
            ClosedLoopJob(job),
            refs,
            out_dir,
            executor,
            scenes_per_shard=args.scenes_per_shard or args.batch_size,
            resume=args.resume,
            progress=progress,
        )
    except CordriverError as exc:
        report_error(exc)
        return 1
    finally:
        bar.close()
        close_executor(executor)
    for s in skipped:
        err(f"warning: skipped {s['input']}: {s['reason']}")
    if res.data["num_scenes"] == 0:
        err("error: no readable scene in the inputs")
        return 1
    failed: dict[str, list[str]] = {}
    for r in res.reports:  # reported and counted; the other shards went on
        if r.error and not r.status_counts.get(UNREADABLE):
            failed.setdefault(r.error, []).append(r.scene_id or r.input.removeprefix("scene:"))
    for f in res.data["mode_failures"]:  # a mode that failed on a batch: its other modes' results are kept
        failed.setdefault(f"{f['agents']} agents: {f['reason']}", []).extend(f["scenes"])
    for reason, ids in failed.items():
        err(f"warning: failed: {', '.join(ids)}: {reason}")
    failed_chunks = [{"scenes": ids, "reason": reason} for reason, ids in failed.items()]
    resumed = res.data["num_skipped"]
    simulated = res.data["simulated_s"]
    timings = {k: v for k, v in res.data["timings_s"].items() if k != "wall"}
    input_of = res.inputs()  # scene id -> input
    order = {key: i for i, key in enumerate(dict.fromkeys(r.key for r in refs))}
    rank = {sid: order.get(key, 0) for sid, key in input_of.items()}
    results = sorted(res.scenarios(), key=lambda r: (agents.index(r.agents), rank[r.scene_id]))
    samples = sorted(res.pdms(), key=lambda p: (rank[p.scene_id], p.step))
    scene_ids = sorted(input_of, key=rank.__getitem__)

    pdms_by_scene: dict[str, float] = {}
    for sid in dict.fromkeys(p.scene_id for p in samples):
        pdms_by_scene[sid] = float(np.mean([p.score for p in samples if p.scene_id == sid]))
    header = [
        "scene",
        "agents",
        "score",
        "NC",
        "DAC",
        "DDC",
        "MP",
        "EP",
        "TTC",
        "SL",
        "C",
        "#fault",
        "prog m",
        "PDMS",
        "DS",
        "success",
    ]
    table = format_table(header, _scenario_rows(results, pdms_by_scene), align_left=2)

    agg: dict[str, dict] = {}
    lines = []
    for mode in agents:
        rows = [r.nuplan for r in results if r.agents == mode]
        a = aggregate(rows, NuPlanScores.SUBSCORES, num_bootstrap=args.bootstrap, seed=args.seed)
        agg[MODES[mode]] = {k: v.to_dict() for k, v in a.items()}
        lines.append(
            [
                MODES[mode],
                _fmt(a["score"].mean),
                f"[{_fmt(a['score'].ci_low)}, {_fmt(a['score'].ci_high)}]",
                str(len(rows)),
            ]
        )
    for mode in agents:
        drives = [r.driving for r in results if r.agents == mode and r.driving is not None]
        if not drives:
            continue
        a = aggregate(drives, DrivingScore.SUBSCORES, num_bootstrap=args.bootstrap, seed=args.seed)
        ds_name, sr_name = DS_MODES[mode]
        agg[ds_name] = {k: v.to_dict() for k, v in a.items()}
        for name, key in ((ds_name, "score"), (sr_name, "success")):
            lines.append(
                [
                    name,
                    _fmt(a[key].mean),
                    f"[{_fmt(a[key].ci_low)}, {_fmt(a[key].ci_high)}]",
                    str(len(drives)),
                ]
            )
    if samples:
        a = aggregate(samples, PDMSResult.SUBSCORES, num_bootstrap=args.bootstrap, seed=args.seed)
        agg["PDMS"] = {k: v.to_dict() for k, v in a.items()}
        lines.append(
            [
                "PDMS",
                _fmt(a["score"].mean),
                f"[{_fmt(a['score'].ci_low)}, {_fmt(a['score'].ci_high)}]",
                str(len(samples)),
            ]
        )
    summary_table = format_table(["score", "mean", "95% CI", "n"], lines)
    sub_lines = []
    for name, sub in agg.items():
        sub_lines.append(
            [name]
            + [_fmt(v["mean"], 3) if v["mean"] is not None else "-" for k, v in sub.items() if k != "score"]
        )
    sub_header_nuplan = ["", "NC", "DAC", "DDC", "MP", "EP", "TTC", "SL", "C"]
    ds_sub = [r for r in sub_lines if r[0].startswith("DS-")]
    ds_table = format_table(["", "RC", "penalty", "SR"], ds_sub) if ds_sub else ""
    subs = [r for r in sub_lines if r[0] != "PDMS" and not r[0].startswith("DS-")]
    sub_table = format_table(sub_header_nuplan, subs) if subs else ""
    pdms_sub = [r for r in sub_lines if r[0] == "PDMS"]
    pdms_table = format_table(["", "NC", "DAC", "TTC", "EP", "C"], pdms_sub) if pdms_sub else ""

    anim_paths = []
    to_animate = list(args.animate_scenes) if args.animate_scenes else scene_ids[: args.animate]
    if to_animate:
        import warnings

        from cordriver.errors import DataQualityWarning
        from cordriver.sim.rollout import simulate_scene
        from cordriver.sim.world import SceneWorld
        from cordriver.viz_closedloop import animate_rollout

        ref_of = {r.key: r for r in refs}
        for sid in to_animate:
            if sid not in input_of:
                err(f"warning: --animate-scenes: no scene {sid!r}")
                continue
            with warnings.catch_warnings():  # quirk notes stay in Scene.warnings, as in the workers
                warnings.simplefilter("ignore", DataQualityWarning)
                scene = ref_of[input_of[sid]].load()  # the driver reads only the scenes it animates
            world = SceneWorld(scene)
            for mode in agents:
                rollout = simulate_scene(world, job.make_planner(), dataclasses.replace(sim, agents=mode))
                path = out_dir / "animations" / f"{sid}_{mode}.{args.format}"
                try:
                    anim_paths.append(
                        str(animate_rollout(rollout, world, path, fps=args.fps, stride=args.stride))
                    )
                except CordriverError as exc:
                    err(f"warning: animation not written: {exc}")

    wall = time.perf_counter() - t_start
    startup = _process_age_s(wall) - wall  # interpreter and imports before this command ran
    sim_s = max(timings.get("simulate", 0.0), 1e-9)
    summary = (
        f"{len(scene_ids)} scenes x {len(agents)} agent modes, {simulated:.0f} simulated s, {len(samples)} PDMS samples "
        f"in {wall:.1f} s wall ({startup:.1f} s start-up before): {_speed(simulated / (wall + startup))} real time "
        f"end to end (start-up, reading, simulation, scores, PDMS{', animations' if anim_paths else ''}), "
        f"{_speed(simulated / sim_s)} in the simulator alone"
        + (f"; {len(skipped)} unreadable inputs skipped" if skipped else "")
        + (f"; {sum(len(f['scenes']) for f in failed_chunks)} scenes failed" if failed_chunks else "")
        + (f"; {resumed} scenes resumed from {out_dir / 'parts'}" if resumed else "")
    )
    text = (
        "\n\n".join(x for x in [table, summary_table, sub_table, pdms_table, ds_table, summary] if x) + "\n"
    )
    print(text, end="")

    report = {
        "planner": args.planner,
        "agents": list(agents),
        "inputs": [str(d) for d in data],
        "aggregate": agg,
        "scenarios": [r.to_dict() for r in results],
        "pdms_samples": [p.to_dict() for p in samples],
        "skipped_inputs": skipped,
        "config": {
            "sim": dataclasses.asdict(sim),
            "nuplan": dataclasses.asdict(metrics),
            "pdms": None if pdms is None else dataclasses.asdict(pdms),
            "driving_score": dataclasses.asdict(job.driving),
        },
        "versions": _versions(),
        "timing_s": {"wall": wall, "startup": startup, **timings},
        "simulated_s": simulated,
        "workers": workers,
        "executor": repr(executor),
        "failed": failed_chunks,
        "resumed_scenes": resumed,
        "animations": anim_paths,
    }
    from cordriver._io import atomic_write_text

    atomic_write_text(out_dir / "closedloop.json", json.dumps(report, indent=1, default=_json_default))
    atomic_write_text(out_dir / "closedloop.txt", text)
    print(
        f"wrote {out_dir / 'closedloop.txt'}, {out_dir / 'closedloop.json'}"
        + (f" and {len(anim_paths)} animations" if anim_paths else "")
    )
    return 3 if failed_chunks else 0


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "closedloop",
        help="closed-loop log replay: nuPlan CLS-NR / CLS-R, NAVSIM PDMS, per scenario and aggregated",
        description=__doc__,
    )
    add_data_arguments(p)
    p.add_argument(
        "--planner",
        default="idm",
        help="logged, constant-velocity, idm, corridor (default idm), or a checkpoint",
    )
    p.add_argument(
        "--mode",
        choices=("reference", "qp", "qp-refined"),
        default=None,
        help="a checkpoint's output (default reference)",
    )
    p.add_argument(
        "--fallback",
        choices=("reference", "slack"),
        default="reference",
        help="a checkpoint's qp modes: a step whose hard QP is not solved keeps the planner's trajectory "
        "(reference; the paper's training rule) or the slack re-solve's (slack; the paper's inference rule)",
    )
    p.add_argument("--device", default="cpu", help="torch device of a checkpoint's model (default cpu)")
    p.add_argument(
        "--agents", nargs="+", choices=tuple(MODES), default=["log"], help="log (CLS-NR) and/or idm (CLS-R)"
    )
    p.add_argument(
        "--tracker",
        choices=("lqr", "perfect", "plan-controls"),
        default="lqr",
        help="how the ego follows the plan: LQR tracking, perfect tracking, or the plan's own controls",
    )
    p.add_argument(
        "--max-duration", type=float, default=None, help="simulate at most this many seconds per scene"
    )
    p.add_argument(
        "--speed-limit",
        type=float,
        default=None,
        help="a speed limit (m/s) for every lane (the data has none)",
    )
    p.add_argument("--no-pdms", action="store_true", help="skip NAVSIM's PDMS")
    add_workers_argument(p)
    add_executor_arguments(p)  # --executor local|ray, --ray-address, --ray-memory-mb
    p.add_argument(
        "--batch-size",
        type=int,
        default=8,
        help="scenes simulated together in one batch by a worker (default 8)",
    )
    p.add_argument(
        "--scenes-per-shard",
        type=int,
        default=None,
        help="scenes per task and per part file in OUTPUT/parts (default: --batch-size)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the scenes a killed run of the same job finished (OUTPUT/parts) and simulate only the others",
    )
    p.add_argument(
        "--animate", type=int, default=1, help="animate the first N scenarios (default 1; 0: none)"
    )
    p.add_argument("--animate-scenes", nargs="*", default=None, help="scene ids to animate instead")
    p.add_argument(
        "--format", choices=("gif", "mp4"), default="gif", help="animation format (mp4 needs imageio-ffmpeg)"
    )
    p.add_argument("--fps", type=float, default=5.0, help="animation frames per second (default 5)")
    p.add_argument(
        "--stride", type=int, default=2, help="simulation steps per frame (default 2: real time at 5 fps)"
    )
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples for the intervals")
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the bootstrap intervals (nothing else is random)"
    )
    add_strict_argument(p)
    add_source_argument(p, dataroot=True)
    p.add_argument(
        "-o", "--output", default="closedloop-report", help="output folder (default closedloop-report)"
    )
    add_overwrite_argument(p, "report in OUTPUT")
    add_threads_argument(p)
    add_quiet_argument(p)
    p.set_defaults(func=run)


__all__ = ["register", "run"]
