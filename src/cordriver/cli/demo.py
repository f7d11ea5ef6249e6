"""``cordriver demo``: the whole pipeline on the embedded default data (synthetic scenes).

1. generate seeded synthetic scenes and summarise them;
2. annotate their corridors (exact maximum empty rectangles, paper preset);
3. plan: a constant-velocity reference, refined by the differentiable corridor QP under the
   annotated corridor (an oracle corridor: a trained planner would predict it);
4. evaluate both trajectories (L2, ACR, CCR) under the exact and the official protocols;
5. draw a scene, its corridor and the two trajectories, and write the predictions in the
   format ``cordriver eval`` reads.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from cordriver.cli._common import format_table

DEFAULT_PROTOCOLS = ("exact", "cordriver")


def run(args) -> int:
    import torch

    from cordriver import viz
    from cordriver.cli.eval import table_ii
    from cordriver.cli.info import scene_row
    from cordriver.corridor import PAPER, MerStatus, annotate_scene, sample_config, sample_obstacles
    from cordriver.metrics import OpenLoopBatch, evaluate, get_protocol, summarize
    from cordriver.metrics.baselines import baseline_prediction
    from cordriver.metrics.predictions import save_predictions
    from cordriver.planning import OFFICIAL, CorridorQP
    from cordriver.scene import iter_samples
    from cordriver.sources.synthetic import generate_scenes
    from cordriver.viz_corridor import corridor_figure

    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    t = time.perf_counter()
    scenes = generate_scenes(args.scenes, seed=args.seed)
    print(f"[1/5] generated {len(scenes)} synthetic scenes in {time.perf_counter() - t:.2f} s")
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

    t = time.perf_counter()
    reference = np.stack([baseline_prediction(s, "constant-velocity")[0] for s in samples])
    layer = CorridorQP(OFFICIAL)
    x0 = torch.tensor([[0.0, 0.0, 0.0, s.speed_mps] for s in samples], dtype=torch.float64)
    with torch.no_grad():
        solved = layer(x0, torch.as_tensor(reference), torch.as_tensor(corridor))
    optimized = solved.trajectory.numpy()
    qp_counts = ", ".join(f"{k} {v}" for k, v in solved.info.counts().items() if v)
    print(f"[3/5] corridor QP on {len(samples)} samples in {time.perf_counter() - t:.2f} s: {qp_counts}")

    t = time.perf_counter()
    summaries = []
    for name, xy in (("constant velocity", reference), ("+ corridor QP", optimized)):
        batch = OpenLoopBatch.from_samples(samples, xy)
        for protocol in args.protocols or DEFAULT_PROTOCOLS:
            s = summarize(evaluate(batch, get_protocol(protocol)), num_bootstrap=200)
            summaries.append((name, s))
    print(f"[4/5] evaluated in {time.perf_counter() - t:.2f} s (oracle corridor from the annotation)")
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
    print(
        f"demo finished in {time.perf_counter() - t_start:.1f} s; "
        f"evaluate the predictions again with: cordriver eval {out / 'predictions.json'} "
        f"--data synthetic:{args.scenes}:{args.seed}"
    )
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="run the whole pipeline on generated scenes (no data needed)")
    p.add_argument("--scenes", type=int, default=4, help="number of synthetic scenes (default 4)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first scene (default 0)")
    p.add_argument(
        "--protocol",
        dest="protocols",
        action="append",
        default=None,
        help="metric protocol(s) to report (default: exact and cordriver)",
    )
    p.add_argument(
        "-o", "--output-dir", default="cordriver-demo", help="folder for the outputs (default cordriver-demo)"
    )
    p.set_defaults(func=run)
