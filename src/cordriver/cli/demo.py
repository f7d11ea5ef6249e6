"""``cordriver demo``: the whole pipeline on the embedded default data (synthetic scenes).

1. generate seeded synthetic scenes and summarise them;
2. annotate their corridors (exact maximum empty rectangles, paper preset);
3. plan: a constant-velocity reference, refined by the differentiable corridor QP under the
   annotated corridor (an oracle corridor: a trained planner would predict it);
4. evaluate both trajectories (L2, ACR, CCR) under the exact and the official protocols;
5. draw a scene, its corridor and the two trajectories, and write the predictions in the
   format ``cordriver eval`` reads;
6. the learned method (unless ``--no-method``): train a tiny M2 planner and a short stage 2
   (T3-1) on more synthetic scenes, predict the test scenes in the three inference modes
   (reference, qp = CorDriver, qp-refined = CorDriver+), evaluate them and draw the corridors.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from cordriver.cli._common import (
    add_overwrite_argument,
    add_quiet_argument,
    add_threads_argument,
    apply_threads,
    err,
    format_table,
)
from cordriver.cli._output import check_output

DEFAULT_PROTOCOLS = ("exact", "cordriver")
# What the demo writes in its folder (the output policy checks these).
DEMO_ENTRIES = (
    "predictions.json",
    "scene.png",
    "corridor.png",
    "method",
    "method_corridors.png",
    "method_metrics.png",
)


def run(args) -> int:
    import torch
    from tqdm import tqdm

    from cordriver import viz
    from cordriver.cli.eval import table_ii
    from cordriver.cli.info import scene_row
    from cordriver.corridor import PAPER, MerStatus, annotate_scene, sample_config, sample_obstacles
    from cordriver.metrics import OpenLoopBatch, evaluate, get_protocol, summarize
    from cordriver.metrics.baselines import baseline_prediction
    from cordriver.metrics.predictions import save_predictions
    from cordriver.planning import OFFICIAL, CorridorQP, Status
    from cordriver.planning.policy import qp_after_planner, qp_start
    from cordriver.scene import iter_samples
    from cordriver.sources.synthetic import generate_scenes
    from cordriver.viz_corridor import corridor_figure

    if args.scenes < 1 or args.method_scenes < 3 or args.method_epochs < 1:
        err(
            "error: --scenes must be >= 1, --method-scenes >= 3 (a train / val / test split) and --method-epochs >= 1"
        )
        return 2
    out = check_output(args.output, kind="folder", entries=DEMO_ENTRIES, overwrite=args.overwrite)
    apply_threads(args)
    t_start = time.perf_counter()
    steps = tqdm(
        total=5 if args.no_method else 6, unit="step", desc="demo", file=sys.stderr, disable=args.quiet
    )

    t = time.perf_counter()
    scenes = generate_scenes(args.scenes, seed=args.seed)
    print(f"[1/5] generated {len(scenes)} synthetic scenes in {time.perf_counter() - t:.2f} s")
    steps.update(1)
    rows = [scene_row(s) for s in scenes]
    header = [h for h in rows[0] if h != "warnings"]
    print(format_table(header, [[r[h] for h in header] for r in rows], align_left=2))

    t = time.perf_counter()
    samples, corridors, statuses = [], [], []
    for scene in scenes:
        result = annotate_scene(scene, PAPER)
        for i, sample in enumerate(iter_samples(scene, sample_config(PAPER))):
            if sample.has_full_future and result.valid[i].all():
                samples.append(sample)
                corridors.append(result.corridor[i])
                statuses.append(result.status[i])
    status = np.concatenate(statuses) if statuses else np.zeros(0, np.int8)
    corridor = np.stack(corridors)
    areas = corridor[..., 3] * corridor[..., 4]
    counts = ", ".join(
        f"{s.name.lower()} {int((status == s).sum())}" for s in MerStatus if (status == s).any()
    )
    print(
        f"[2/5] annotated {len(samples)} samples x 6 steps in {time.perf_counter() - t:.2f} s: {counts}; "
        f"rectangle area median {np.median(areas):.0f} m^2"
    )
    steps.update(1)

    t = time.perf_counter()
    reference = np.stack([baseline_prediction(s, "constant-velocity")[0] for s in samples])
    layer = CorridorQP(OFFICIAL)
    x0, u_prev = qp_start([s.speed_mps for s in samples], [s.accel_mps2 for s in samples], OFFICIAL.vehicle)
    with torch.no_grad():
        pol = qp_after_planner(layer, torch.as_tensor(reference), torch.as_tensor(corridor), x0, u_prev)
    optimized = pol.trajectory.numpy()
    statuses = {st.name.lower(): int((pol.status == st).sum()) for st in Status}
    qp_counts = ", ".join(f"{k} {v}" for k, v in statuses.items() if v)
    qp_counts += "; kept " + ", ".join(f"{k} {v}" for k, v in pol.counts().items() if v)
    print(f"[3/5] corridor QP on {len(samples)} samples in {time.perf_counter() - t:.2f} s: {qp_counts}")
    steps.update(1)

    t = time.perf_counter()
    summaries = []
    for name, xy in (("constant velocity", reference), ("+ corridor QP", optimized)):
        batch = OpenLoopBatch.from_samples(samples, xy)
        for protocol in args.protocols or DEFAULT_PROTOCOLS:
            s = summarize(evaluate(batch, get_protocol(protocol)), num_bootstrap=200)
            summaries.append((name, s))
    print(f"[4/5] evaluated in {time.perf_counter() - t:.2f} s (oracle corridor from the annotation)")
    steps.update(1)
    for name in ("constant velocity", "+ corridor QP"):
        print(f"  {name}:")
        print("  " + table_ii([s for n, s in summaries if n == name]).replace("\n", "\n  "))

    ids = [s.sample_id for s in samples]
    save_predictions(
        out / "predictions.json",
        {sid: {"trajectory": xy, "corridor": c} for sid, xy, c in zip(ids, optimized, corridor, strict=True)},
    )
    pick = int(np.argmax(np.abs(optimized - reference).max(axis=(1, 2))))
    sample = samples[pick]
    fig, ax = viz.new_figure()
    viz.draw_sample(ax, sample)
    viz.save_figure(fig, out / "scene.png")
    fig = corridor_figure(sample, corridor[pick], np.ones(6, bool), obstacles=sample_obstacles(sample, PAPER))
    ax = fig.axes[0]
    for xy, color, label in (
        (reference[pick], "#ff7f0e", "constant velocity"),
        (optimized[pick], "#d62728", "+ corridor QP"),
    ):
        p = viz.to_plot(np.concatenate([[[0.0, 0.0]], xy]))
        ax.plot(p[:, 0], p[:, 1], "s-", color=color, ms=3, lw=1.2, label=label, zorder=6)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    viz.save_figure(fig, out / "corridor.png")
    print(
        f"[5/5] drew {sample.sample_id}: {out / 'scene.png'}, {out / 'corridor.png'}; predictions: {out / 'predictions.json'}"
    )
    steps.update(1)
    if not args.no_method:
        _method(args, out)
        steps.update(1)
    steps.close()
    print(
        f"demo finished in {time.perf_counter() - t_start:.1f} s; "
        f"evaluate the predictions again with: cordriver eval {out / 'predictions.json'} "
        f"--data synthetic:{args.scenes}:{args.seed}"
    )
    return 0


def _method(args, out: Path) -> None:
    """Step 6: tiny M2 + short stage 2, the three inference modes, evaluated and drawn."""
    import dataclasses

    from cordriver import viz_experiments
    from cordriver.experiments import BUDGET_QUICK, Experiment, TableResult, table_markdown
    from cordriver.sources.synthetic import generate_scenes

    t = time.perf_counter()
    budget = dataclasses.replace(
        BUDGET_QUICK, max_epochs=args.method_epochs, stage2_epochs=max(1, args.method_epochs // 6)
    )
    scenes = generate_scenes(args.method_scenes, seed=args.seed + 100)
    ex = Experiment(
        scenes,
        out / "method",
        budget,
        data_label=[f"synthetic:{args.method_scenes}:{args.seed + 100}"],
        progress=lambda m: print(f"      {m}", flush=True),
    )
    print(
        f"[6/6] the learned method on {len(scenes)} more synthetic scenes ({len(ex.split['train'])} train / "
        f"{len(ex.split.get('val', []))} val / {len(ex.split['test'])} test): tiny M2, {budget.max_epochs} epochs, "
        f"then stage 2 (T3-1) {budget.stage2_epochs} epoch(s)",
        flush=True,
    )
    m2 = ex.stage1("M2")
    s2 = ex.stage2("T3-1")
    rows, preds = [], {}
    for key, label, ckpt, mode in (
        ("M2", "M2 (reference)", m2, "reference"),
        ("cordriver", "CorDriver (qp)", s2, "qp"),
        ("cordriver+", "CorDriver+ (qp-refined)", s2, "qp-refined"),
    ):
        preds[key] = ex.predict(ckpt, mode)
        rows.append(ex.row(key, label, mode, preds[key], mode, checkpoint=ckpt))
    result = TableResult(
        "table1",
        rows,
        ex.data_label,
        ex.split,
        dataclasses.asdict(budget),
        len(ex.test_samples),
        time.perf_counter() - t,
        predictions=preds,
    )
    for protocol in budget.protocols:
        print(f"  protocol {protocol}:")
        print("  " + table_markdown(result, protocol).replace("\n", "\n  "))
    for r in rows[1:]:
        print(
            f"  {r.label}: QP "
            + ", ".join(f"{k} {v}" for k, v in r.qp_status.items() if v)
            + f"; kept (fallback {r.fallback}) "
            + ", ".join(f"{k} {v}" for k, v in r.qp_source.items() if v)
        )
    fig = viz_experiments.corridor_samples(
        result, ex.test_samples, ex.test_scenes, "cordriver+", out / "method_corridors.png"
    )
    viz_experiments.metric_bars(result, budget.protocols[0], out / "method_metrics.png")
    print(
        f"  drew {fig} and {out / 'method_metrics.png'} in {time.perf_counter() - t:.0f} s "
        "(a tiny budget: the numbers show that the pipeline runs, not how well the method does)"
    )


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="run the whole pipeline on generated scenes (no data needed)")
    p.add_argument("--scenes", type=int, default=4, help="number of synthetic scenes (default 4)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the synthetic scenes: scene i of steps 1-5 has seed SEED + i, step 6's scenes "
        "SEED + 100 + i (default 0)",
    )
    p.add_argument(
        "--protocol",
        dest="protocols",
        action="append",
        default=None,
        help="metric protocol(s) to report (default: exact and cordriver)",
    )
    p.add_argument("--no-method", action="store_true", help="skip step 6 (training the learned method)")
    p.add_argument("--method-scenes", type=int, default=10, help="synthetic scenes of step 6 (default 10)")
    p.add_argument("--method-epochs", type=int, default=12, help="stage-1 epochs of step 6 (default 12)")
    p.add_argument(
        "-o",
        "--output",
        "--output-dir",
        dest="output",
        default="cordriver-demo",
        help="folder for the outputs (default cordriver-demo)",
    )
    add_overwrite_argument(p, "demo outputs in the folder")
    add_threads_argument(p)
    add_quiet_argument(p)
    p.set_defaults(func=run)
