"""The report page: Jinja2 renders the tables, Plotly draws the charts, offline.

:func:`build_report` returns the page as a string and, in folder mode, the asset files it
links to (``assets/...``); it writes nothing. Single-file mode inlines everything (the
plotly.js bundle, PNG figures and GIF animations as ``data:`` URIs), so the page works from
a file URL with no network. The page's own script only sorts and filters tables and shows
the figure or animation of a clicked row; every chart is a Plotly figure.
"""

from __future__ import annotations

import base64
import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

from cordriver.errors import InputError
from cordriver.report import tables as T
from cordriver.report.runs import AnnotationRun, ClosedLoopRun, ExperimentRun, OpenLoopRun, Run

logger = logging.getLogger(__name__)

INSTALL_HINT = 'cordriver report needs the report extra: pip install "cordriver[report]" (jinja2, plotly)'
MIME = {".png": "image/png", ".gif": "image/gif", ".mp4": "video/mp4", ".js": "text/javascript"}


@dataclass(frozen=True)
class SampleFigure:
    """The picture of one open-loop sample, made by the caller (the CLI draws it with :mod:`cordriver.viz_corridor`).

    Attributes:
        png: PNG bytes. caption: what the picture shows (corridor source, prediction drawn or not).
    """

    png: bytes
    caption: str


@dataclass(frozen=True)
class SampleInfo:
    """What the report knows of an open-loop sample beyond the eval JSON (from the scenes)."""

    command: str
    source: str


@dataclass(frozen=True)
class Report:
    """A built page.

    Attributes:
        html: the page. assets: relative path -> bytes of the files it links to (empty in
            single-file mode).
    """

    html: str
    assets: dict[str, bytes] = field(default_factory=dict)


def require_extra():
    """jinja2 and plotly, or an :class:`InputError` naming the ``report`` extra."""
    try:
        import jinja2
        import plotly
    except ImportError:
        raise InputError(INSTALL_HINT) from None
    return jinja2, plotly


class _Assets:
    """Files the page shows: inlined as ``data:`` URIs or collected under ``assets/``."""

    def __init__(self, embed: bool) -> None:
        self.embed = embed
        self.files: dict[str, bytes] = {}

    def add(self, name: str, data: bytes, suffix: str) -> str:
        if self.embed:
            return f"data:{MIME.get(suffix, 'application/octet-stream')};base64,{base64.b64encode(data).decode()}"
        rel = f"assets/{len(self.files):04d}-{re.sub(r'[^A-Za-z0-9_.-]', '_', name)[:80]}{suffix}"
        self.files[rel] = data
        return rel

    def add_file(self, path: Path) -> str:
        return self.add(path.stem, path.read_bytes(), path.suffix.lower())


def _plot(fig, top: int = 40) -> str:
    import plotly.io as pio

    fig.update_layout(margin={"l": 50, "r": 20, "t": top, "b": 40}, height=300 + top, template="plotly_white")
    return pio.to_html(fig, full_html=False, include_plotlyjs=False, config={"displaylogo": False})


def _experiment_chart(run: ExperimentRun) -> str | None:
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    protocols = run.data.get("budget", {}).get("protocols", [])
    if not protocols:
        return None
    protocol = protocols[0]
    metrics = (("l2", "L2 avg (m)"), ("acr", "ACR avg (%)"), ("ccr", "CCR avg (%)"))
    fig = make_subplots(rows=1, cols=3, subplot_titles=[t for _, t in metrics])
    labels = [r["label"] for r in run.data["rows"]]
    for col, (m, _) in enumerate(metrics, start=1):
        vals, lo, hi = [], [], []
        for r in run.data["rows"]:
            s = r["summaries"][protocol]
            v = s["values"][m]["avg"]
            vals.append(v)
            lo.append(
                v - s["ci_low"][m]["avg"] if T.is_finite(v) and T.is_finite(s["ci_low"][m]["avg"]) else 0
            )
            hi.append(
                s["ci_high"][m]["avg"] - v if T.is_finite(v) and T.is_finite(s["ci_high"][m]["avg"]) else 0
            )
        fig.add_trace(
            go.Bar(
                x=labels,
                y=vals,
                error_y={"type": "data", "array": hi, "arrayminus": lo},
                name=m,
                showlegend=False,
            ),
            row=1,
            col=col,
        )
    fig.update_layout(title=f"Avg. with 95 % bootstrap interval, protocol {protocol}")
    return _plot(fig, top=80)


def _open_loop_chart(run: OpenLoopRun) -> str | None:
    import plotly.graph_objects as go

    if not run.has_per_sample:
        return None
    fig = go.Figure()
    for protocol in run.data["per_sample"]:
        fig.add_trace(
            go.Histogram(x=list(T.per_sample_l2(run, protocol).values()), name=protocol, opacity=0.6)
        )
    fig.update_layout(barmode="overlay", title="per-sample L2 avg (m)", xaxis_title="L2 avg (m)")
    return _plot(fig)


def _closed_loop_chart(runs: list[ClosedLoopRun]) -> str:
    import plotly.graph_objects as go

    fig = go.Figure()
    for i, run in enumerate(runs):
        names = list(run.data["aggregate"])
        aggs = [run.data["aggregate"][n]["score"] for n in names]
        mean = [a["mean"] for a in aggs]
        plus = [a["ci_high"] - a["mean"] if T.is_finite(a.get("ci_high")) else 0 for a in aggs]
        minus = [a["mean"] - a["ci_low"] if T.is_finite(a.get("ci_low")) else 0 for a in aggs]
        fig.add_trace(
            go.Bar(
                x=names,
                y=mean,
                name=f"{i + 1}: {run.data.get('planner')}",
                error_y={"type": "data", "array": plus, "arrayminus": minus},
            )
        )
    fig.update_layout(
        barmode="group", title="closed-loop scores, mean with 95 % bootstrap interval", yaxis_range=[0, 1.05]
    )
    return _plot(fig)


def _diff_chart(table: T.Table, delta_col: str, title: str) -> str:
    import plotly.graph_objects as go

    j = table.header.index(delta_col)
    x = [" / ".join(k.split("|")) for k in table.row_keys]
    y = [r[j].sort for r in table.rows]
    fig = go.Figure(go.Bar(x=x, y=y))
    fig.update_layout(title=title, yaxis_title=delta_col, xaxis={"type": "category"})
    return _plot(fig)


def build_report(
    runs: list[Run],
    *,
    sample_figures: dict[str, SampleFigure] | None = None,
    sample_info: dict[str, SampleInfo] | None = None,
    scene_dt_s: dict[str, float] | None = None,
    embed: bool = True,
    title: str = "cordriver report",
) -> Report:
    """The page of ``runs`` (see the module docstring).

    Args:
        runs: from :func:`cordriver.report.find_runs`.
        sample_figures: sample id -> its picture (open-loop rows without one say so).
        sample_info: sample id -> command and source (the filters; ``?`` without).
        scene_dt_s: closed-loop scene id -> its step in seconds (events then show their time).
        embed: one self-contained file (``True``) or a page plus ``assets/`` files.
        title: the page title.

    Raises:
        InputError: no runs, or the report extra (jinja2, plotly) is not installed.
    """
    jinja2, _ = require_extra()
    import markupsafe  # a dependency of jinja2
    import plotly.offline

    if not runs:
        raise InputError("cordriver report: no runs given")
    figures = sample_figures or {}
    info = {k: {"command": v.command, "source": v.source} for k, v in (sample_info or {}).items()}
    assets = _Assets(embed)
    media: dict[str, dict] = {}

    experiments = []
    for run in [r for r in runs if isinstance(r, ExperimentRun)]:
        experiments.append(
            {
                "run": run,
                "meta": T.experiment_meta(run),
                "tables": T.experiment_tables(run),
                "qp": T.qp_statuses(run),
                "chart": _experiment_chart(run),
                "figures": [(f.name, assets.add_file(f)) for f in run.figures],
            }
        )

    open_loop = []
    ol_runs = [r for r in runs if isinstance(r, OpenLoopRun)]
    for k, run in enumerate(ol_runs):
        per_sample = {}
        if run.has_per_sample:
            for protocol in run.data["per_sample"]:
                per_sample[protocol] = T.per_sample_table(run, protocol, info)
        open_loop.append(
            {
                "id": f"ol{k}",
                "run": run,
                "summary": T.open_loop_summary(run),
                "corridor": T.flatten(run.data.get("corridor") or {}),
                "per_sample": per_sample,
                "chart": _open_loop_chart(run),
            }
        )
    shown = {sid for ol in open_loop for t in ol["per_sample"].values() for sid in t.row_keys}
    for sid in sorted(shown & set(figures)):
        media[f"fig:{sid}"] = {
            "src": assets.add(sid.replace("/", "_"), figures[sid].png, ".png"),
            "caption": figures[sid].caption,
        }

    cl_runs = [r for r in runs if isinstance(r, ClosedLoopRun)]
    closed_loop = None
    if cl_runs:
        table = T.closed_loop_table(cl_runs)
        for i, run in enumerate(cl_runs):
            for s in run.data["scenarios"]:
                key = T.scenario_key(i, s["scene_id"], s["agents"])
                anim = run.animations.get((s["scene_id"], s["agents"]))
                media[f"cl:{key}"] = {
                    "src": assets.add_file(anim) if anim is not None else None,
                    "caption": f"run {i + 1} ({run.data.get('planner')}): {s['scene_id']}, agents {s['agents']}",
                    "events": T.scenario_events(
                        run, s["scene_id"], s["agents"], (scene_dt_s or {}).get(s["scene_id"])
                    ),
                }
        closed_loop = {
            "runs": cl_runs,
            "table": table,
            "aggregate": T.closed_loop_aggregate(cl_runs),
            "chart": _closed_loop_chart(cl_runs),
        }

    diffs = []
    for j, b in enumerate(cl_runs[1:], start=2):
        t = T.closed_loop_diff(cl_runs[0], b)
        diffs.append(
            {
                "title": f"closed loop: run {j} ({b.data.get('planner')}) minus run 1 ({cl_runs[0].data.get('planner')})",
                "table": t,
                "chart": _diff_chart(t, "Δ score", "Δ score per scenario (B - A), largest change first")
                if t.rows
                else None,
            }
        )
    with_ps = [r for r in ol_runs if r.has_per_sample]
    for b in with_ps[1:]:
        a = with_ps[0]
        for protocol in a.data["per_sample"]:
            if protocol in b.data["per_sample"]:
                t = T.open_loop_diff(a, b, protocol)
                diffs.append(
                    {
                        "title": f"open loop ({protocol}): {b.name} minus {a.name}",
                        "table": t,
                        "chart": _diff_chart(
                            t, "Δ L2 avg", "Δ L2 avg per sample (B - A), largest change first"
                        )
                        if t.rows
                        else None,
                    }
                )

    annotations = [r for r in runs if isinstance(r, AnnotationRun)]
    plotly_js = plotly.offline.get_plotlyjs()
    plotly_src = None if embed else assets.add("plotly", plotly_js.encode(), ".js")
    env = jinja2.Environment(
        loader=jinja2.PackageLoader("cordriver.report", "templates"),
        autoescape=jinja2.select_autoescape(["html", "j2"]),
        undefined=jinja2.StrictUndefined,
    )
    html = env.get_template("report.html.j2").render(
        title=title,
        runs=runs,
        experiments=experiments,
        open_loop=open_loop,
        closed_loop=closed_loop,
        diffs=diffs,
        annotations=annotations,
        num_figures=sum(1 for k in media if k.startswith("fig:")),
        media_json=json.dumps(media).replace("</", "<\\/"),
        plotly_js=plotly_js if embed else None,
        plotly_src=plotly_src,
        markup=markupsafe.Markup,
    )
    return Report(html, dict(assets.files))


__all__ = ["INSTALL_HINT", "Report", "SampleFigure", "SampleInfo", "build_report", "require_extra"]
