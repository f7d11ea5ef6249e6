"""The report's tables as plain data (header, rows of cells), from the runs' JSON.

Nothing here renders HTML; :mod:`cordriver.report.page` does. Each cell is a
:class:`Cell`: the text shown and the value a column sorts by (``None``: sorts last).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from cordriver.report.runs import ClosedLoopRun, ExperimentRun, OpenLoopRun

# nuPlan sub-scores as closedloop.json names them, with the column titles of closedloop.txt
NUPLAN_COLUMNS = (
    ("score", "score"),
    ("no_at_fault_collisions", "NC"),
    ("drivable_area_compliance", "DAC"),
    ("driving_direction_compliance", "DDC"),
    ("making_progress", "MP"),
    ("progress", "EP"),
    ("ttc_within_bound", "TTC"),
    ("speed_limit_compliance", "SL"),
    ("comfort", "C"),
)
PDMS_SUBSCORES = ("no_at_fault_collisions", "drivable_area_compliance", "ttc", "progress", "comfort")
AGENT_MODES = {"log": "CLS-NR", "idm": "CLS-R"}
DRIVING_KEY = "driving"  # the scenario's Bench2Drive-style driving score block (cordriver.sim.driving_score)
HORIZONS = ("1s", "2s", "3s")


@dataclass(frozen=True)
class Cell:
    """One table cell: ``text`` shown, ``sort`` the value it sorts by (``None``: last)."""

    text: str
    sort: float | str | None = None


@dataclass(frozen=True)
class Table:
    """A table: ``header`` titles, ``rows`` of cells, and per row a key and attributes.

    Attributes:
        row_keys: per row, the id a click looks up (a sample id, a scenario key) or ``""``.
        row_attrs: per row, ``data-*`` attributes the filters read (``{"command": "left"}``).
    """

    header: tuple[str, ...]
    rows: list[list[Cell]]
    row_keys: list[str] = field(default_factory=list)
    row_attrs: list[dict] = field(default_factory=list)


def is_finite(x) -> bool:
    return x is not None and isinstance(x, int | float) and math.isfinite(x)


def num(x, digits: int = 3) -> Cell:
    """A number cell; ``-`` (sorting last) for ``None`` / NaN."""
    return Cell(f"{x:.{digits}f}", float(x)) if is_finite(x) else Cell("-", None)


# --------------------------------------------------------------------------------------------
# Experiments
# --------------------------------------------------------------------------------------------


def experiment_tables(run: ExperimentRun) -> dict[str, Table]:
    """protocol -> the table in the paper's layout, cell for cell as ``<table>.md``.

    The cells come from :func:`cordriver.experiments.table_markdown` on the run's JSON, so
    the page and the markdown the experiment wrote cannot disagree.
    """
    from cordriver.experiments import Row, TableResult, table_markdown

    d = run.data
    result = TableResult(
        name=d["table"],
        rows=[Row(**r) for r in d["rows"]],
        data=d.get("data", []),
        split=d.get("split", {}),
        budget=d.get("budget", {}),
        num_test_samples=d.get("num_test_samples", 0),
        wall_s=d.get("wall_s", float("nan")),
        split_given=d.get("split_given", False),
    )
    out = {}
    for protocol in d.get("budget", {}).get("protocols", ()):
        lines = table_markdown(result, protocol).splitlines()
        split = [[c.strip() for c in line.strip().strip("|").split(" | ")] for line in lines]
        header, body = split[0], split[2:]
        rows = []
        for cells in body:
            row = []
            for c in cells:
                head = c.split(" ")[0]
                try:
                    row.append(Cell(c, float(head)))
                except ValueError:
                    row.append(Cell(c, c))
            rows.append(row)
        out[protocol] = Table(tuple(header), rows, [r.key for r in result.rows])
    return out


def experiment_meta(run: ExperimentRun) -> list[tuple[str, str]]:
    """What a table was made from: data, split, budget, seeds, intervals, time (label, text)."""
    d = run.data
    b = d.get("budget", {})
    split = d.get("split", {})
    given = d.get("split_given", False)
    return [
        ("data", ", ".join(d.get("data", [])) or "(scenes given in memory)"),
        (
            "split",
            ("given: " if given else f"scene-level, seed {b.get('split_seed')}: ")
            + f"{len(split.get('train', []))} train / {len(split.get('val', []))} val / "
            f"{len(split.get('test', []))} test scenes, {d.get('num_test_samples')} test samples",
        ),
        ("protocols", ", ".join(b.get("protocols", []))),
        (
            "budget",
            f"planner {b.get('size')}, features {b.get('features')}, stage 1 {b.get('max_epochs')} epochs, "
            f"stage 2 {b.get('stage2_epochs')} epochs (fallback {b.get('stage2_fallback')}, QP gradient "
            f"{b.get('qp_gradient', 'hard')}), batch {b.get('batch_size')}"
            + (
                f", at most {b['limit_train_batches']} steps per epoch"
                if b.get("limit_train_batches")
                else ""
            ),
        ),
        ("seed", f"training {b.get('seed')}, split {b.get('split_seed')}"),
        (
            "intervals",
            f"Avg. [95 % bootstrap interval over test samples, {b.get('num_bootstrap')} resamples]",
        ),
        ("wall time", f"{d.get('wall_s', float('nan')):.0f} s"),
    ]


def qp_statuses(run: ExperimentRun) -> list[str]:
    """``"KEY: solved 10, slack 2"`` per row with QP statuses."""
    return [
        f"{r['key']}: " + ", ".join(f"{k} {v}" for k, v in r["qp_status"].items() if v)
        for r in run.data["rows"]
        if r.get("qp_status")
    ]


# --------------------------------------------------------------------------------------------
# Open loop
# --------------------------------------------------------------------------------------------


def open_loop_summary(run: OpenLoopRun) -> Table:
    """Table II layout: one row per protocol, the value and its interval below it in each cell."""
    header = ["protocol", "valid"] + [
        f"{m} {c}" for m in ("L2 (m)", "ACR (%)", "CCR (%)") for c in (*HORIZONS, "Avg.")
    ]
    rows = []
    for name, p in run.data["protocols"].items():
        row = [Cell(name, name), Cell(str(p.get("num_valid")), p.get("num_valid"))]
        for m, digits in (("l2", 3), ("acr", 2), ("ccr", 2)):
            for c in (*HORIZONS, "avg"):
                v, lo, hi = p["values"][m][c], p["ci_low"][m][c], p["ci_high"][m][c]
                cell = num(v, digits)
                if is_finite(lo) and is_finite(hi):
                    cell = Cell(f"{cell.text} [{lo:.{digits}f}, {hi:.{digits}f}]", cell.sort)
                row.append(cell)
        rows.append(row)
    return Table(tuple(header), rows, [""] * len(rows))


def flatten(d: dict, prefix: str = "") -> list[tuple[str, str]]:
    """``(dotted key, text)`` of every leaf of a nested dict (numbers to 4 significant digits)."""
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += flatten(v, key + ".")
        else:
            out.append((key, f"{v:.4g}" if isinstance(v, float) else str(v)))
    return out


def per_sample_table(run: OpenLoopRun, protocol: str, info: dict) -> Table:
    """Per sample: L2 at 1 / 2 / 3 s and their mean, agent and curb collision at 1 / 2 / 3 s.

    ``info`` maps a sample id to ``{"command": ..., "source": ...}`` (from the data the run
    evaluated; ``?`` where the data was not read). Invalid samples (left out by the protocol)
    are listed with ``-``.
    """
    ps = run.data["per_sample"][protocol]
    header = (
        ("sample", "scene", "keyframe", "command", "source", "valid")
        + tuple(f"L2 {h}" for h in HORIZONS)
        + ("L2 avg",)
        + tuple(f"agent coll. {h}" for h in HORIZONS)
        + tuple(f"curb coll. {h}" for h in HORIZONS)
    )
    rows, keys, attrs = [], [], []
    for i, sid in enumerate(ps["sample_id"]):
        scene, _, keyframe = sid.rpartition("/")
        meta = info.get(sid, {})
        valid = bool(ps["valid"][i])
        l2 = ps["l2"][i]
        finite = [x for x in l2 if is_finite(x)]
        row = [
            Cell(sid, sid),
            Cell(scene, scene),
            Cell(keyframe, int(keyframe) if keyframe.isdigit() else keyframe),
            Cell(meta.get("command", "?"), meta.get("command", "?")),
            Cell(meta.get("source", "?"), meta.get("source", "?")),
            Cell("yes" if valid else "no", int(valid)),
        ]
        row += [num(x if valid else None) for x in l2]
        row.append(num(sum(finite) / len(finite) if valid and len(finite) == len(l2) else None))
        for name in ("agent_collision", "curb_collision"):
            row += [num(x if valid else None, 0) for x in ps[name][i]]
        rows.append(row)
        keys.append(sid)
        attrs.append({"command": meta.get("command", "?"), "source": meta.get("source", "?"), "scene": scene})
    return Table(header, rows, keys, attrs)


def per_sample_l2(run: OpenLoopRun, protocol: str) -> dict[str, float]:
    """Sample id -> mean L2 over the horizons, for valid samples with every horizon finite."""
    ps = run.data["per_sample"][protocol]
    out = {}
    for sid, valid, l2 in zip(ps["sample_id"], ps["valid"], ps["l2"], strict=True):
        if valid and all(is_finite(x) for x in l2):
            out[sid] = sum(l2) / len(l2)
    return out


# --------------------------------------------------------------------------------------------
# Closed loop
# --------------------------------------------------------------------------------------------


def scenario_key(run_index: int, scene_id: str, agents: str) -> str:
    return f"{run_index}|{scene_id}|{agents}"


def pdms_by_scene(run: ClosedLoopRun) -> dict[str, float]:
    """Scene id -> mean PDMS over its samples (as ``closedloop.txt`` shows it)."""
    sums: dict[str, list[float]] = {}
    for p in run.data.get("pdms_samples", []):
        if is_finite(p.get("score")):
            sums.setdefault(p["scene_id"], []).append(p["score"])
    return {k: sum(v) / len(v) for k, v in sums.items()}


def closed_loop_table(runs: list[ClosedLoopRun]) -> Table:
    """Every planner's scenarios: nuPlan score and sub-scores, at-fault count, progress, PDMS
    (non-reactive rows) and the driving score where a run records one."""
    has_ds = any(DRIVING_KEY in s for r in runs for s in r.data["scenarios"])
    header = ("run", "planner", "scene", "agents", "mode") + tuple(t for _, t in NUPLAN_COLUMNS)
    header += ("#fault", "progress m", "PDMS") + (("DS", "success") if has_ds else ())
    rows, keys, attrs = [], [], []
    for i, run in enumerate(runs):
        pdms = pdms_by_scene(run)
        for s in run.data["scenarios"]:
            n = s["nuplan"]
            faults = sum(1 for c in n.get("collisions", []) if c.get("at_fault"))
            row = [
                Cell(str(i + 1), i + 1),
                Cell(str(run.data.get("planner", "?")), str(run.data.get("planner", "?"))),
                Cell(s["scene_id"], s["scene_id"]),
                Cell(s["agents"], s["agents"]),
                Cell(AGENT_MODES.get(s["agents"], s["agents"]), s["agents"]),
            ]
            row += [num(n.get(k), 3 if k == "score" else 2) for k, _ in NUPLAN_COLUMNS]
            row.append(Cell(str(faults), faults))
            row.append(
                Cell(
                    f"{n.get('ego_progress_m', 0):.0f}/{n.get('expert_progress_m', 0):.0f}",
                    n.get("ego_progress_m"),
                )
            )
            row.append(num(pdms.get(s["scene_id"]) if s["agents"] == "log" else None))
            if has_ds:
                ds = s.get(DRIVING_KEY) or {}
                row.append(num(ds.get("score"), 3))
                ok = ds.get("success")
                row.append(
                    Cell("-" if ok is None else ("yes" if ok else "no"), -1 if ok is None else float(ok))
                )
            rows.append(row)
            keys.append(scenario_key(i, s["scene_id"], s["agents"]))
            attrs.append({"run": str(i + 1), "scene": s["scene_id"], "agents": s["agents"]})
    return Table(header, rows, keys, attrs)


def closed_loop_aggregate(runs: list[ClosedLoopRun]) -> Table:
    """Per run and score (CLS-NR, CLS-R, PDMS): the mean, its bootstrap interval, the count."""
    rows = []
    for i, run in enumerate(runs):
        for name, sub in run.data["aggregate"].items():
            a = sub["score"]
            ci = (
                f"[{a['ci_low']:.3f}, {a['ci_high']:.3f}]"
                if is_finite(a.get("ci_low")) and is_finite(a.get("ci_high"))
                else "-"
            )
            rows.append(
                [Cell(str(i + 1), i + 1), Cell(str(run.data.get("planner")), str(run.data.get("planner")))]
                + [
                    Cell(name, name),
                    num(a.get("mean")),
                    Cell(ci, a.get("ci_low")),
                    Cell(str(a["count"]), a["count"]),
                ]
            )
    return Table(("run", "planner", "score", "mean", "95% CI", "n"), rows, [""] * len(rows))


def scenario_events(run: ClosedLoopRun, scene_id: str, agents: str, dt_s: float | None = None) -> list[str]:
    """What fired in a scenario, from what ``closedloop.json`` records.

    Per-step records exist for collisions (simulation step, agent, kind, fault) and for
    NAVSIM's PDMS samples (each is its own 4 s simulation from the logged state at a log
    step; listed when a sub-score is below 1); the other nuPlan checks are recorded per
    scenario only (a failed comfort check by name, a zero sub-score by name), so they are
    listed without a step. With the scene's step ``dt_s`` a step also gets its time, the
    ``t=`` the animation's frames show in their title.
    """

    def at(step) -> str:
        return f"step {step}" + (f" (t = {step * dt_s:.1f} s)" if dt_s and isinstance(step, int) else "")

    s = next((s for s in run.data["scenarios"] if s["scene_id"] == scene_id and s["agents"] == agents), None)
    if s is None:
        return []
    n = s["nuplan"]
    out = []
    for c in n.get("collisions", []):
        out.append(
            f"{at(c.get('step'))}: collision with agent {c.get('agent')} ({c.get('object_class')}, "
            f"{c.get('kind')}, {'at fault' if c.get('at_fault') else 'not at fault'}, "
            f"ego delta-v {c.get('ego_delta_v_mps', float('nan')):.1f} m/s)"
        )
    if agents == "log":
        for p in run.data.get("pdms_samples", []):
            if p["scene_id"] != scene_id:
                continue
            low = [f"{k} {p[k]:.2f}" for k in PDMS_SUBSCORES if is_finite(p.get(k)) and p[k] < 1.0]
            if low:
                out.append(f"log {at(p['step'])}: PDMS sample {p['score']:.2f} ({', '.join(low)})")
    failed = [k for k, ok in n.get("comfort_checks", {}).items() if not ok]
    if failed:
        out.append("whole scenario: comfort checks failed: " + ", ".join(failed))
    zeros = [t for k, t in NUPLAN_COLUMNS[1:] if is_finite(n.get(k)) and n[k] == 0.0]
    if zeros:
        out.append("whole scenario: sub-scores at 0: " + ", ".join(zeros))
    if n.get("min_ttc_s") is not None:
        out.append(f"whole scenario: minimum time to collision {n['min_ttc_s']:.2f} s")
    return out


# --------------------------------------------------------------------------------------------
# Two runs side by side
# --------------------------------------------------------------------------------------------


def closed_loop_diff(a: ClosedLoopRun, b: ClosedLoopRun) -> Table:
    """Per scenario of both runs: each sub-score of run A, of run B, and B - A, sorted by
    ``|B - A|`` of the score, then by the summed ``|B - A|`` of the sub-scores (largest first)."""
    index = {(s["scene_id"], s["agents"]): s["nuplan"] for s in a.data["scenarios"]}
    pa, pb = pdms_by_scene(a), pdms_by_scene(b)
    items = []
    for s in b.data["scenarios"]:
        key = (s["scene_id"], s["agents"])
        if key not in index:
            continue
        na, nb = index[key], s["nuplan"]
        deltas = {
            k: nb[k] - na[k] for k, _ in NUPLAN_COLUMNS if is_finite(na.get(k)) and is_finite(nb.get(k))
        }
        if key[1] == "log" and key[0] in pa and key[0] in pb:
            deltas["pdms"] = pb[key[0]] - pa[key[0]]
        change = (abs(deltas.get("score", 0.0)), sum(abs(v) for v in deltas.values()))
        items.append((change, key, na, nb, deltas))
    items.sort(key=lambda x: x[0], reverse=True)
    header = ("scene", "agents", "score A", "score B", "Δ score") + tuple(
        f"Δ {t}" for _, t in NUPLAN_COLUMNS[1:]
    )
    header += ("PDMS A", "PDMS B", "Δ PDMS", "Σ|Δ|")
    rows, keys = [], []
    for change, (sid, agents), na, nb, d in items:
        row = [Cell(sid, sid), Cell(agents, agents), num(na.get("score")), num(nb.get("score"))]
        row += [Cell(f"{d['score']:+.3f}", d["score"]) if "score" in d else Cell("-")]
        row += [Cell(f"{d[k]:+.2f}", d[k]) if k in d else Cell("-") for k, _ in NUPLAN_COLUMNS[1:]]
        is_log = agents == "log"
        row += [num(pa.get(sid) if is_log else None), num(pb.get(sid) if is_log else None)]
        row += [Cell(f"{d['pdms']:+.3f}", d["pdms"]) if "pdms" in d else Cell("-")]
        row.append(num(change[1]))
        rows.append(row)
        keys.append(f"{sid}|{agents}")
    return Table(header, rows, keys)


def open_loop_diff(a: OpenLoopRun, b: OpenLoopRun, protocol: str) -> Table:
    """Per sample valid in both runs: mean L2 of A, of B, B - A, sorted by ``|B - A|`` (largest first)."""
    la, lb = per_sample_l2(a, protocol), per_sample_l2(b, protocol)
    both = sorted((sid for sid in la if sid in lb), key=lambda s: abs(lb[s] - la[s]), reverse=True)
    rows = [[Cell(s, s), num(la[s]), num(lb[s]), Cell(f"{lb[s] - la[s]:+.3f}", lb[s] - la[s])] for s in both]
    return Table(("sample", "L2 avg A", "L2 avg B", "Δ L2 avg"), rows, list(both))


__all__ = [
    "AGENT_MODES",
    "Cell",
    "is_finite",
    "NUPLAN_COLUMNS",
    "PDMS_SUBSCORES",
    "Table",
    "closed_loop_aggregate",
    "closed_loop_diff",
    "closed_loop_table",
    "experiment_meta",
    "experiment_tables",
    "flatten",
    "open_loop_diff",
    "open_loop_summary",
    "pdms_by_scene",
    "per_sample_l2",
    "per_sample_table",
    "qp_statuses",
    "scenario_events",
    "scenario_key",
]
