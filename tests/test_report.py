"""``cordriver report``: the page from real outputs of closedloop, eval, annotate and an experiment table.

The outputs are made here by the commands themselves on tiny synthetic data (two scenes, a few
simulated seconds); the experiment table is made by :class:`cordriver.experiments.Experiment`
with its baseline rows (a trained table takes minutes) and written the way ``cordriver
experiment`` writes it. The browser tests open the page in headless Chromium (Debian's
``chromium``, driven by Playwright); they skip without one, and fail instead under
``CORDRIVER_REQUIRE_BROWSER=1`` (CI installs the browser and sets it).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
from pathlib import Path

import pytest

pytest.importorskip("jinja2", reason="the report extra (jinja2) is not installed")
pytest.importorskip("plotly", reason="the report extra (plotly) is not installed")

from cordriver.cli.main import main  # noqa: E402
from cordriver.report import ClosedLoopRun, ExperimentRun, OpenLoopRun, build_report, find_runs  # noqa: E402
from cordriver.report import tables as T  # noqa: E402


def _write_experiment(out: Path) -> Path:
    """A Table 1 of the two built-in baselines on synthetic scenes, written as ``cordriver experiment`` does."""
    from cordriver import viz_experiments
    from cordriver._io import atomic_write_text
    from cordriver.experiments import BUDGET_QUICK, Experiment, TableResult, report_markdown
    from cordriver.sources import read_inputs

    scenes = [r.scene for r in read_inputs(["synthetic:4"])]
    budget = dataclasses.replace(BUDGET_QUICK, num_bootstrap=20)
    ex = Experiment(scenes, out, budget, data_label=["synthetic:4"])
    rows = [
        ex.row("cv", "Constant velocity", "logged speed along the heading", ex.baseline("constant-velocity")),
        ex.row("ctr", "Constant turn rate", "logged speed and yaw rate", ex.baseline("constant-turn-rate")),
    ]
    result = TableResult(
        "table1", rows, ex.data_label, ex.split, dataclasses.asdict(budget), len(ex.test_samples), 0.0
    )
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "table1.md", report_markdown(result))
    atomic_write_text(out / "table1.json", json.dumps(result.to_dict(), indent=1))
    viz_experiments.metric_bars(result, budget.protocols[0], out / "figures" / "table1_metrics.png")
    return out


@pytest.fixture(scope="module")
def outputs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("runs")
    common = ["--data", "synthetic:2", "--agents", "log", "idm", "--max-duration", "4", "--bootstrap", "20"]
    assert (
        main(
            [
                "closedloop",
                *common,
                "--planner",
                "constant-velocity",
                "--animate",
                "1",
                "-o",
                str(d / "cl_cv"),
            ]
        )
        == 0
    )
    assert main(["closedloop", *common, "--planner", "idm", "--animate", "0", "-o", str(d / "cl_idm")]) == 0
    for name in ("constant-velocity", "constant-turn-rate"):
        argv = ["eval", "--data", "synthetic:2", "--baseline", name, "--per-sample", "--bootstrap", "20"]
        assert (
            main(
                [*argv, "--protocol", "exact", "--protocol", "cordriver", "-o", str(d / f"eval_{name}.json")]
            )
            == 0
        )
    assert main(["annotate", "synthetic:2", "-o", str(d / "ann.parquet"), "-q"]) == 0
    _write_experiment(d / "exp")
    return d


def _inputs(d: Path) -> list[str]:
    names = [
        "exp",
        "cl_cv",
        "cl_idm",
        "eval_constant-velocity.json",
        "eval_constant-turn-rate.json",
        "ann.parquet",
    ]
    return [str(d / n) for n in names]


def test_find_runs_reads_each_kind(outputs):
    runs = find_runs(_inputs(outputs))
    kinds = [type(r).__name__ for r in runs]
    assert kinds == [
        "ExperimentRun",
        "ClosedLoopRun",
        "ClosedLoopRun",
        "OpenLoopRun",
        "OpenLoopRun",
        "AnnotationRun",
    ]
    cl = runs[1]
    assert set(cl.animations) == {("synthetic-00000", "log"), ("synthetic-00000", "idm")}
    assert [f.name for f in runs[0].figures] == ["table1_metrics.png"]


def test_find_runs_errors_name_the_path(tmp_path):
    from cordriver.errors import InputError, SourceReadError

    with pytest.raises(InputError, match=re.escape(str(tmp_path / "nope"))):
        find_runs([tmp_path / "nope"])
    with pytest.raises(InputError, match="no output of experiment"):
        find_runs([tmp_path])
    bad = tmp_path / "x.json"
    bad.write_text("{")
    with pytest.raises(SourceReadError, match="x.json: not JSON"):
        find_runs([bad])
    bad.write_text(json.dumps({"scenarios": [{"scene_id": "a"}], "aggregate": {}}))
    with pytest.raises(SourceReadError, match="x.json: unexpected content: a scenario without"):
        find_runs([bad])


def test_experiment_table_is_the_markdown_table(outputs):
    """The page's cells are those of ``table1.md`` (the experiment's own markdown), row by row."""
    (run,) = [r for r in find_runs([outputs / "exp"]) if isinstance(r, ExperimentRun)]
    md = (outputs / "exp" / "table1.md").read_text().split("Protocol `")
    tables = T.experiment_tables(run)
    assert list(tables) == ["cordriver", "exact"]
    for protocol, t in tables.items():
        block = next(b for b in md if b.startswith(protocol + "`"))
        lines = [ln for ln in block.splitlines() if ln.startswith("|")]
        assert [c.strip() for c in lines[0].strip("|").split("|")] == list(t.header)
        for line, row in zip(lines[2:], t.rows, strict=True):
            assert [c.strip() for c in line.strip("|").split("|")] == [c.text for c in row]
    meta = dict(T.experiment_meta(run))
    assert meta["data"] == "synthetic:4" and "seed" in meta and "200" not in meta["intervals"]
    assert "20 resamples" in meta["intervals"]


def test_closed_loop_table_matches_closedloop_txt(outputs):
    """Score and sub-scores per scenario equal the rows ``closedloop`` printed into closedloop.txt."""
    runs = [r for r in find_runs([outputs / "cl_cv"]) if isinstance(r, ClosedLoopRun)]
    t = T.closed_loop_table(runs)
    txt = (outputs / "cl_cv" / "closedloop.txt").read_text().splitlines()
    names = txt[0].replace("prog m", "prog_m").split()  # scene agents score NC ... PDMS DS success
    rows = [ln.split() for ln in txt[2:]]
    printed = {(f[0], f[1]): dict(zip(names, f, strict=False)) for f in rows if len(f) == len(names)}
    assert len(printed) == len(t.rows) == 4
    h = list(t.header)
    for row in t.rows:
        key = (row[h.index("scene")].text, row[h.index("agents")].text)
        for col in ["score", "NC", "DAC", "DDC", "MP", "EP", "TTC", "SL", "C", "DS", "success"]:
            assert row[h.index(col)].text == printed[key][col], col
        if key[1] == "log":
            assert row[h.index("PDMS")].text == printed[key]["PDMS"]


def test_closed_loop_diff_is_b_minus_a_sorted_by_change(outputs):
    a, b = (r for r in find_runs([outputs / "cl_cv", outputs / "cl_idm"]) if isinstance(r, ClosedLoopRun))
    t = T.closed_loop_diff(a, b)
    sa = {(s["scene_id"], s["agents"]): s["nuplan"]["score"] for s in a.data["scenarios"]}
    sb = {(s["scene_id"], s["agents"]): s["nuplan"]["score"] for s in b.data["scenarios"]}
    h = list(t.header)
    deltas = [row[h.index("Δ score")].sort for row in t.rows]
    for row, d in zip(t.rows, deltas, strict=True):
        key = (row[0].text, row[1].text)
        assert d == pytest.approx(sb[key] - sa[key])
    assert [abs(x) for x in deltas] == sorted((abs(x) for x in deltas), reverse=True)
    assert len(t.rows) == len(sa)


def test_open_loop_tables(outputs):
    a, b = (
        r
        for r in find_runs(
            [outputs / "eval_constant-velocity.json", outputs / "eval_constant-turn-rate.json"]
        )
    )
    assert isinstance(a, OpenLoopRun) and a.has_per_sample
    t = T.per_sample_table(a, "exact", {})
    assert len(t.rows) == a.data["num_samples"] and t.row_attrs[0]["scene"] == "synthetic-00000"
    diff = T.open_loop_diff(a, b, "exact")
    la, lb = T.per_sample_l2(a, "exact"), T.per_sample_l2(b, "exact")
    assert [r[0].text for r in diff.rows] == sorted(
        (s for s in la if s in lb), key=lambda s: -abs(lb[s] - la[s])
    )


def test_build_report_single_file_is_self_contained(outputs):
    report = build_report(find_runs(_inputs(outputs)))
    assert not report.assets
    html = report.html
    # nothing is fetched at view time: no external script, stylesheet, image or frame
    assert not re.search(r"""<(script|link|img|iframe)[^>]+(src|href)=["']?(https?:)?//""", html)
    assert html.count("data:image/gif;base64,") == 2 and "data:image/png;base64," in html
    assert "Plotly.newPlot" in html


def test_cli_report_file_and_folder(outputs, tmp_path, capsys):
    page = tmp_path / "report.html"
    assert main(["report", *_inputs(outputs), "-o", str(page), "--max-figures", "2"]) == 0
    assert "2 sample figures" in capsys.readouterr().out
    html = page.read_text()
    assert html.count('"src": "data:image/png;base64,') == 2
    folder = tmp_path / "site"
    assert main(["report", *_inputs(outputs), "-o", str(folder), "--no-figures"]) == 0
    html = (folder / "index.html").read_text()
    linked = re.findall(r'"(assets/[^"]+)"', html)
    assert linked and all((folder / p).is_file() for p in linked)
    assert any(p.endswith(".js") for p in linked) and '<script src="assets/' in html
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_cli_output_policy(outputs, tmp_path, capsys):
    page = tmp_path / "r.html"
    assert main(["report", str(outputs / "cl_cv"), "-o", str(page), "--no-figures"]) == 0
    before = page.read_bytes()
    capsys.readouterr()
    assert main(["report", str(outputs / "cl_cv"), "-o", str(page), "--no-figures"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"error: {page}: exists; pass --overwrite to replace it"
    assert page.read_bytes() == before
    assert main(["report", str(outputs / "cl_cv"), "-o", str(page), "--no-figures", "--overwrite"]) == 0
    # the output is never one of the inputs
    assert main(["report", str(outputs / "cl_cv"), "-o", str(outputs / "cl_cv"), "--no-figures"]) == 1
    assert "is an input folder" in capsys.readouterr().err
    j = outputs / "eval_constant-velocity.json"
    before = j.read_bytes()
    assert main(["report", str(j), "-o", str(j), "--overwrite", "--no-figures"]) == 1
    assert "is an input" in capsys.readouterr().err and j.read_bytes() == before
    # an unwritable place is refused before anything is built
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        assert main(["report", str(outputs / "cl_cv"), "-o", str(ro / "r.html")]) == 1
        assert "cannot write" in capsys.readouterr().err


def test_missing_extra_is_one_line(outputs, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "plotly", None)  # import plotly raises ImportError
    assert main(["report", str(outputs / "cl_cv"), "-o", str(outputs / "never.html")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'pip install "cordriver[report]"' in err
    assert not (outputs / "never.html").exists()


# --------------------------------------------------------------------------------------------
# In a real browser
# --------------------------------------------------------------------------------------------


def _browser():
    """Playwright's sync API and the Chromium executable, or a skip (a failure under CORDRIVER_REQUIRE_BROWSER=1)."""
    chromium = os.environ.get("CORDRIVER_CHROMIUM", "/usr/bin/chromium")
    required = os.environ.get("CORDRIVER_REQUIRE_BROWSER") == "1"
    reason = None
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        reason = "playwright is not installed (pip install playwright)"
    executable = shutil.which(chromium) or (chromium if Path(chromium).is_file() else None)
    if reason is None and executable is None:
        reason = f"no Chromium at {chromium} (apt-get install chromium, or set CORDRIVER_CHROMIUM)"
    if reason:
        if required:
            pytest.fail(f"CORDRIVER_REQUIRE_BROWSER=1: {reason}")
        pytest.skip(reason)
    return sync_playwright, executable


@pytest.fixture(scope="module")
def page_file(outputs, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("page") / "report.html"
    assert main(["report", *_inputs(outputs), "-o", str(path), "--max-figures", "4"]) == 0
    return path


def _artefacts(tmp_path: Path) -> Path:
    d = Path(os.environ.get("CORDRIVER_TEST_ARTEFACTS", tmp_path))
    d.mkdir(parents=True, exist_ok=True)
    return d


def test_page_in_chromium(page_file, outputs, tmp_path):
    """Tables render, sorting and filtering work, a click loads an animation and a figure, no console errors."""
    sync_playwright, executable = _browser()
    runs = find_runs(_inputs(outputs))
    num_scenarios = sum(len(r.data["scenarios"]) for r in runs if isinstance(r, ClosedLoopRun))
    num_samples = next(r for r in runs if isinstance(r, OpenLoopRun)).data["num_samples"]
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.set_default_timeout(120_000)  # plotly.js alone takes ~10 s to load on a busy 2-core machine
            errors = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            requests = []
            page.on("request", lambda r: requests.append(r.url))
            page.goto(page_file.as_uri(), wait_until="load", timeout=180_000)

            # tables render, with every row
            assert page.locator("#exp0-cordriver tbody tr").count() == 2
            assert page.locator("#cl-scenarios tbody tr").count() == num_scenarios
            assert page.locator("#ol0-exact tbody tr").count() == num_samples
            assert page.locator(".js-plotly-plot").count() >= 4  # Plotly drew its charts

            # sorting: a header click sorts ascending, a second descending, by the numbers
            col = [t.strip() for t in page.locator("#cl-scenarios thead th").all_inner_texts()].index(
                "progress m"
            )
            th = page.locator("#cl-scenarios thead th").nth(col)

            def column():
                return [
                    float(v)
                    for v in page.locator(f"#cl-scenarios tbody tr td:nth-child({col + 1})").evaluate_all(
                        "tds => tds.map(td => td.dataset.v)"
                    )
                ]

            original = column()
            th.click()
            assert column() == sorted(original)
            th.click()
            assert column() == sorted(original, reverse=True)

            # filters: one scene of the per-sample table
            page.select_option(".filters[data-target=ol0] select[data-attr=scene]", "synthetic-00001")
            visible = page.locator("#ol0-exact tbody tr:visible")
            assert 0 < visible.count() < num_samples
            assert set(visible.evaluate_all("rs => rs.map(r => r.dataset.scene)")) == {"synthetic-00001"}
            page.select_option(".filters[data-target=ol0] select[data-attr=scene]", "")

            page.select_option(".filters[data-target=cl] select[data-attr=agents]", "idm")
            visible = page.locator("#cl-scenarios tbody tr:visible")
            assert visible.count() == num_scenarios // 2
            assert set(visible.evaluate_all("rs => rs.map(r => r.dataset.agents)")) == {"idm"}
            page.select_option(".filters[data-target=cl] select[data-attr=agents]", "")

            # a click on an animated scenario shows its GIF (decoded) and what fired
            page.locator("#cl-scenarios tbody tr[data-key='cl:0|synthetic-00000|log']").click()
            img = page.locator("#cl-viewer img.animation")
            img.wait_for()
            page.wait_for_function(
                "() => { const i = document.querySelector('#cl-viewer img.animation'); return i && i.complete && i.naturalWidth > 0; }"
            )
            assert page.locator("#cl-viewer h4").count() == 1
            events = page.locator("#cl-viewer ul.events li").all_inner_texts()
            assert events and all("(t = " in e for e in events if e.startswith(("step", "log step")))
            # a click on an open-loop row with a figure shows it
            page.locator("#ol0-exact thead th", has_text="L2 avg").click()
            page.locator("#ol0-exact thead th", has_text="L2 avg").click()
            page.locator("#ol0-exact tbody tr").first.click()
            page.wait_for_function(
                "() => { const i = document.querySelector('#ol0-viewer img.figure'); return i && i.complete && i.naturalWidth > 0; }"
            )

            out = _artefacts(tmp_path) / "report_page.png"
            page.screenshot(path=str(out), full_page=True)
            assert out.stat().st_size > 10_000
            assert errors == []
            assert [u for u in requests if not u.startswith(("file:", "data:"))] == []
        finally:
            browser.close()


def test_scenario_events_list_what_the_json_records(outputs):
    """Every collision and every PDMS sample with a sub-score below 1 is listed, with its step."""
    for run in (
        r for r in find_runs([outputs / "cl_cv", outputs / "cl_idm"]) if isinstance(r, ClosedLoopRun)
    ):
        for s in run.data["scenarios"]:
            events = T.scenario_events(run, s["scene_id"], s["agents"])
            steps = [e.split(":")[0] for e in events if "collision with agent" in e]
            assert steps == [f"step {c['step']}" for c in s["nuplan"]["collisions"]]
            timed = T.scenario_events(run, s["scene_id"], s["agents"], dt_s=0.1)
            steps = [e.split(":")[0] for e in timed if "collision with agent" in e]
            assert steps == [
                f"step {c['step']} (t = {0.1 * c['step']:.1f} s)" for c in s["nuplan"]["collisions"]
            ]
            low = [
                p["step"]
                for p in run.data["pdms_samples"]
                if p["scene_id"] == s["scene_id"] and min(p[k] for k in T.PDMS_SUBSCORES) < 1
            ]
            listed = [int(e.split(":")[0].split()[2]) for e in events if "PDMS sample" in e]
            assert listed == (low if s["agents"] == "log" else [])


def test_no_browser_skips_with_the_reason_or_fails_when_required(monkeypatch):
    pytest.importorskip("playwright", reason="playwright is not installed")
    monkeypatch.setenv("CORDRIVER_CHROMIUM", "/nonexistent/chromium")
    monkeypatch.delenv("CORDRIVER_REQUIRE_BROWSER", raising=False)
    with pytest.raises(pytest.skip.Exception, match="no Chromium at /nonexistent/chromium"):
        _browser()
    monkeypatch.setenv("CORDRIVER_REQUIRE_BROWSER", "1")
    with pytest.raises(pytest.fail.Exception, match="CORDRIVER_REQUIRE_BROWSER=1: no Chromium"):
        _browser()


def test_predictions_file_with_corridors(outputs, tmp_path, capsys):
    """A predictions file with corridors (written by ``save_predictions``: the constant-velocity
    trajectory and, as its corridor, the annotated one) is drawn with its predicted corridor;
    ``eval --annotations``'s corridor metrics are shown."""
    from cordriver.corridor import load_annotations
    from cordriver.metrics.baselines import baseline_prediction
    from cordriver.metrics.predictions import save_predictions
    from cordriver.scene import iter_samples
    from cordriver.sources import read_inputs

    ann = load_annotations(outputs / "ann.parquet")
    preds = {}
    for scene in (r.scene for r in read_inputs(["synthetic:2"])):
        for s in iter_samples(scene):
            xy, yaw = baseline_prediction(s, "constant-velocity")
            preds[s.sample_id] = {
                "trajectory": xy,
                "yaw": yaw,
                "corridor": ann.corridor[ann.index(s.scene_id, s.keyframe)],
            }
    save_predictions(tmp_path / "preds.json", preds)
    ev = tmp_path / "eval_preds.json"
    argv = ["eval", str(tmp_path / "preds.json"), "--data", "synthetic:2", "--protocol", "exact"]
    assert (
        main(
            [
                *argv,
                "--per-sample",
                "--bootstrap",
                "0",
                "--annotations",
                str(outputs / "ann.parquet"),
                "-o",
                str(ev),
            ]
        )
        == 0
    )
    page = tmp_path / "r.html"
    capsys.readouterr()
    assert main(["report", str(ev), "-o", str(page), "--max-figures", "1"]) == 0
    html = page.read_text()
    assert "predicted corridor (obstacle points of its first and last valid step), red: prediction: " in html
    assert "prediction_in_gt_corridor.mean_fraction_inside" in html
