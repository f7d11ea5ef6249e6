"""``cordriver report RUN... -o report.html`` (or ``-o DIR``): one static page of the runs.

``RUN`` is an output folder or file of ``experiment`` (``table*.json``), ``eval -o`` (best with
``--per-sample``), ``closedloop`` (``closedloop.json`` and its ``animations/``) or ``annotate``
(the Parquet file, with its ``.summary.json``). The page needs no server and no network:
``-o NAME.html`` writes one self-contained file (plotly.js, figures and animations inlined);
any other ``-o`` is a folder with ``index.html`` and ``assets/``.

Open-loop rows link to a figure of their sample, drawn now from the data the eval run
evaluated (its ``data`` inputs, read again; paths are taken relative to the current folder)
with the corridor of a given annotation file when it has the sample, else the sample's BEV,
and the prediction when the run was a built-in baseline or its predictions file is there.
The output never replaces an input; an existing output needs ``--overwrite``; the page is
written to a temporary name and renamed.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

from cordriver.cli._common import err
from cordriver.errors import CordriverError, InputError

LARGE_PAGE_BYTES = 25_000_000  # a single file past this gets a hint about folder mode


def _inputs(runs) -> set[Path]:
    """Every file and folder the runs were read from (resolved)."""
    out = set()
    for r in runs:
        out |= {r.path.resolve(), r.path.parent.resolve()}
        out |= {Path(a).resolve() for a in getattr(r, "animations", {}).values()}
        out |= {f.resolve() for f in getattr(r, "figures", ())}
    return out


def check_output(output: Path, folder: bool, inputs: set[Path], overwrite: bool) -> None:
    """Refuse an output that is an input, exists without ``overwrite`` or cannot be written.

    Raises:
        InputError: with the path and the reason.
    """
    out = output.resolve()
    targets = [out / "index.html", out / "assets"] if folder else [out]
    for t in [out, *targets]:
        if t in inputs and (t != out or not folder):
            raise InputError(f"{output}: is an input of this report; choose another output")
    if folder and out in inputs:
        raise InputError(f"{output}: is an input folder of this report; choose another output folder")
    if folder and out.exists() and not out.is_dir():
        raise InputError(f"{output}: exists and is not a folder")
    if not folder and out.is_dir():
        raise InputError(
            f"{output}: is a folder; give a file name ending in .html, or a folder without .html"
        )
    existing = [t for t in targets if t.exists()]
    if existing and not overwrite:
        raise InputError(f"{existing[0]}: exists; pass --overwrite to replace it")
    parent = out if folder and out.is_dir() else out.parent
    while not parent.exists():
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{output}: cannot write in {parent} (permission denied)")


def _sample_extras(runs, max_figures: int):
    """Command and source of each open-loop sample, and up to ``max_figures`` sample figures.

    The figures go to the samples that fired first (an agent or curb collision at any horizon
    under the run's first protocol), then to the largest mean L2; one run after another. A
    sample's corridor is the predicted one when the predictions file has it, else the
    ground truth of a given annotation file, else none (the BEV is drawn).
    """
    import numpy as np

    from cordriver.cli._common import read_scenes_skipping
    from cordriver.corridor import load_annotations
    from cordriver.corridor.obstacles import PAPER, sample_obstacles
    from cordriver.metrics.baselines import BASELINES, baseline_prediction
    from cordriver.metrics.predictions import load_predictions
    from cordriver.report import AnnotationRun, OpenLoopRun, SampleFigure, SampleInfo
    from cordriver.scene import iter_samples

    annotations = []
    for r in runs:
        if isinstance(r, AnnotationRun):
            if r.path.is_file():
                annotations.append(load_annotations(r.path))
            else:
                err(f"warning: {r.path}: annotation file not found; its corridors are not drawn")
    info, figures = {}, {}
    budget = max_figures
    for run in [r for r in runs if isinstance(r, OpenLoopRun) and r.has_per_sample]:
        scenes, skipped = read_scenes_skipping(run.data.get("data", []))
        if skipped:
            err(
                f"warning: {run.path}: {len(skipped)} of its data inputs not readable here; their samples have no figure"
            )
        samples = {s.sample_id: s for scene in scenes for s in iter_samples(scene)}
        sources = {scene.scene_id: scene.source for scene in scenes}
        for sid, s in samples.items():
            info[sid] = SampleInfo(s.command.name.lower(), sources.get(s.scene_id, "?"))
        label = run.data.get("predictions", "")
        preds = {}
        if label not in BASELINES and label:
            # as eval recorded it: relative to where eval ran, else beside the eval JSON
            found = next((p for p in (Path(label), run.path.parent / label) if p.is_file()), None)
            if found is not None:
                preds = load_predictions(found)
            else:
                err(f"warning: {run.path}: predictions file {label} not found; predictions are not drawn")
        ps = next(iter(run.data["per_sample"].values()))
        order = []
        for i, sid in enumerate(ps["sample_id"]):
            fired = any(v for v in ps["agent_collision"][i] + ps["curb_collision"][i] if v is not None)
            l2 = [x for x in ps["l2"][i] if x is not None]
            order.append((not fired, -(sum(l2) / len(l2)) if l2 else 0.0, sid))
        for _, _, sid in sorted(order):
            if budget <= 0:
                break
            if sid in figures or sid not in samples:
                continue
            s = samples[sid]
            if label in BASELINES:
                pred = baseline_prediction(s, label)[0]
                what = f"prediction: {label} baseline"
            elif sid in preds:
                pred = preds[sid]["trajectory"]
                what = f"prediction: {label}"
            else:
                pred, what = None, "prediction not drawn (predictions file not found)"
            corridor, source = None, ""
            if "corridor" in preds.get(sid, {}):
                c = preds[sid]["corridor"]
                corridor, source = (c, np.ones(len(c), bool), None, PAPER), "predicted corridor"
            for ann in [] if corridor is not None else annotations:
                try:
                    row = ann.index(s.scene_id, s.keyframe)
                except KeyError:
                    continue
                corridor = (ann.corridor[row], ann.valid[row], ann.status[row], ann.config)
                source = "ground-truth corridor from the annotation file"
                break
            from cordriver.viz_report import sample_png

            if corridor is not None:
                try:
                    obstacles = sample_obstacles(s, corridor[3])
                except CordriverError:
                    obstacles = None
                png = sample_png(s, pred, corridor[0], corridor[1], corridor[2], obstacles)
                caption = f"{sid}: {source} (obstacle points of its first and last valid step), red: {what}"
            else:
                png = sample_png(s, pred)
                caption = f"{sid}: BEV (no annotation file has this sample), red: {what}"
            figures[sid] = SampleFigure(png, caption)
            budget -= 1
    return info, figures


def _scene_steps(runs) -> dict[str, float]:
    """Scene id -> step (s) of the closed-loop runs' scenes that have a collision or a PDMS
    sample, read again from the runs' recorded inputs (unreadable ones are left out)."""
    from cordriver.cli._common import read_scenes_skipping
    from cordriver.report import ClosedLoopRun

    out: dict[str, float] = {}
    for run in [r for r in runs if isinstance(r, ClosedLoopRun)]:
        wanted = {s["scene_id"] for s in run.data["scenarios"] if s["nuplan"].get("collisions")}
        wanted |= {p["scene_id"] for p in run.data.get("pdms_samples", [])}
        if not wanted - out.keys():
            continue
        scenes, skipped = read_scenes_skipping(run.data.get("inputs", []))
        if skipped:
            err(
                f"warning: {run.path}: {len(skipped)} of its data inputs not readable here; their events have no time"
            )
        out |= {s.scene_id: float(s.dt_s) for s in scenes if s.scene_id in wanted}
    return out


def _write_folder(out: Path, html: str, assets: dict[str, bytes]) -> None:
    """Write ``index.html`` and ``assets/`` in a temporary folder beside ``out``, then move them in."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".report-", dir=out))
    try:
        (tmp / "assets").mkdir()
        for rel, data in assets.items():
            (tmp / rel).write_bytes(data)
        (tmp / "index.html").write_text(html, encoding="utf-8")
        if (out / "assets").exists():
            shutil.rmtree(out / "assets")
        os.replace(tmp / "assets", out / "assets")
        os.replace(tmp / "index.html", out / "index.html")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run(args) -> int:
    from cordriver._io import atomic_write_text

    output = Path(args.output)
    folder = output.suffix.lower() != ".html"
    try:
        from cordriver.report import build_report, find_runs, require_extra

        require_extra()  # before reading anything
        runs = find_runs(args.runs)
        check_output(output, folder, _inputs(runs), args.overwrite)
        info, figures = _sample_extras(runs, 0 if args.no_figures else args.max_figures)
        report = build_report(
            runs,
            sample_figures=figures,
            sample_info=info,
            scene_dt_s=_scene_steps(runs),
            embed=not folder,
            title=args.title,
        )
    except CordriverError as exc:
        err(f"error: {exc}")
        return 1
    try:
        if folder:
            _write_folder(output, report.html, report.assets)
            where = output / "index.html"
        else:
            output.parent.mkdir(parents=True, exist_ok=True)
            where = atomic_write_text(output, report.html)
    except OSError as exc:
        err(f"error: {output}: cannot write ({exc.strerror or exc})")
        return 1
    size = len(report.html.encode()) + sum(len(v) for v in report.assets.values())
    kinds = {}
    for r in runs:
        kinds[type(r).__name__] = kinds.get(type(r).__name__, 0) + 1
    print(
        f"wrote {where} ({size / 1e6:.1f} MB{f', {len(report.assets)} assets' if folder else ''}) from "
        + ", ".join(f"{v} {k}" for k, v in kinds.items())
        + f"; {len(figures)} sample figures"
    )
    if not folder and size > LARGE_PAGE_BYTES:
        err(f"note: {where} is {size / 1e6:.0f} MB; -o DIR writes the same page as a folder of smaller files")
    sys.stdout.flush()
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report",
        help="one static HTML page of experiment / eval / closedloop / annotate outputs (no server)",
        description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n")[1],
    )
    p.add_argument("runs", nargs="+", metavar="RUN", help="output folders or files of the other commands")
    p.add_argument(
        "-o",
        "--output",
        required=True,
        help="NAME.html: one self-contained file; anything else: a folder with index.html and assets/",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument(
        "--max-figures",
        type=int,
        default=30,
        help="open-loop samples drawn (default 30: the ones that collided first, then the largest L2)",
    )
    p.add_argument("--no-figures", action="store_true", help="draw no sample figures (faster)")
    p.add_argument("--title", default="cordriver report", help="the page title")
    p.set_defaults(func=run)


__all__ = ["check_output", "register", "run"]
