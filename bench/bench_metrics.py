"""Benchmark: batched open-loop metrics against a naive per-sample loop with full grids.

Run from the repository root:

    python bench/bench_metrics.py [--data DIR] [--naive 40] [--repeat 5]

1. On every keyframe of the real scenes, predictions = constant-velocity baseline (so that
   there are collisions to find): ``evaluate`` per protocol on the whole batch, best of
   ``--repeat`` runs, as ms per sample and samples per second (all three horizons, agents
   and curbs, prediction and GT). Building the batch from samples is timed separately.
2. The same protocol as the official code computes it, per sample: allocate the
   ``6 x 1000 x 1000`` float64 obstacle grids and the boundary grid, draw every obstacle box with
   ``fillPoly`` and every boundary segment with ``line`` (``cv2`` when installed, else our
   exact re-implementation drawing into the full grid), then look the footprint cells up.
   It runs on the first ``--naive`` valid samples; its flags must equal the batched ones
   (asserted), and the ratio is per sample on the same samples, in the same process. This
   is a lean re-creation (no torch conversions, no per-agent Python objects), so it is
   faster than the official code's ~110 ms per sample per protocol.
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "nuscenes-mini-scenarionet"


def naive_flags(batch, protocol, indices, use_cv2: bool):
    """Per-step (pred, gt) agent and curb flags, one sample at a time, full grids."""
    from cordriver.metrics import evaluation as ev
    from cordriver.metrics import raster as ras
    from cordriver.metrics.raster import draw_line, fill_poly

    cv2 = None
    if use_cv2:
        import cv2  # type: ignore[import-not-found]
    g = protocol.grid_size
    lattice = ras.footprint_lattice(protocol)
    out = []
    for i in indices:
        one = _one(batch, i)
        frame = ev._to_working_frame(one, protocol, one.pred_xy, np.nan_to_num(one.gt_xy))
        on = ev._obstacle_mask(one, protocol, frame)
        boxes = frame.boxes.copy()
        if protocol.agent_size == "t0":
            boxes[..., 3:5] = frame.t0[:, :, None, 3:5]
        if protocol.agent_swap_length_width:
            boxes = boxes[..., [0, 1, 2, 4, 3]]
        vx, vy = ras.agent_vertex_cells(boxes, protocol)
        grids = np.zeros((6, g, g))  # as the official code: fresh float64 grids per sample
        for t in range(6):
            for a in range(one.num_agents):
                if on[0, a, t]:
                    pts = np.stack([vx[0, a, t], vy[0, a, t]], -1).astype(np.int32)
                    if cv2 is not None:
                        cv2.fillPoly(grids[t], [pts], 1)
                    else:
                        grids[t] = np.maximum(grids[t], fill_poly(np.zeros((g, g), np.uint8), pts))
        bpts, lo, so = ev._prepare_boundaries(one, protocol, frame)
        seg = ras.boundary_vertex_cells(bpts, protocol) if len(bpts) else np.zeros((0, 2), np.int64)
        curb = np.zeros((g, g))
        for k in range(len(lo) - 1):
            for s in range(lo[k], lo[k + 1] - 1):
                p1, p2 = tuple(int(v) for v in seg[s]), tuple(int(v) for v in seg[s + 1])
                if cv2 is not None:
                    cv2.line(curb, p1, p2, 1, 1, cv2.LINE_8)
                else:
                    curb = np.maximum(curb, draw_line(np.zeros((g, g), np.uint8), p1, p2))
        flags = np.zeros((2, 2, 6), bool)
        for j, xy in enumerate((frame.pred, frame.gt)):
            cells = ras.footprint_cells(xy, ras.protocol_headings(xy, protocol), protocol, lattice)[0]
            for t in range(6):
                c = cells[t]
                flags[0, j, t] = grids[t][c[:, 1], c[:, 0]].any()
                flags[1, j, t] = curb[c[:, 1], c[:, 0]].any()
        out.append(flags)
    return np.stack(out)


def _one(batch, i):
    """Sample ``i`` of ``batch`` as a batch of one."""
    from dataclasses import replace

    lo, so = batch.boundary_line_offsets, batch.boundary_sample_offsets
    l0, l1 = so[i], so[i + 1]
    p0, p1 = lo[l0], lo[l1]
    pick = lambda x: None if x is None else x[i : i + 1]  # noqa: E731
    return replace(
        batch,
        pred_xy=batch.pred_xy[i : i + 1],
        gt_xy=batch.gt_xy[i : i + 1],
        gt_valid=batch.gt_valid[i : i + 1],
        agent_boxes=batch.agent_boxes[i : i + 1],
        agent_valid=batch.agent_valid[i : i + 1],
        agent_box_t0=batch.agent_box_t0[i : i + 1],
        agent_valid_t0=batch.agent_valid_t0[i : i + 1],
        agent_category=batch.agent_category[i : i + 1],
        gt_yaw=pick(batch.gt_yaw),
        pred_yaw=pick(batch.pred_yaw),
        agent_num_lidar_points=pick(batch.agent_num_lidar_points),
        ego_dims=pick(batch.ego_dims),
        boundary_points=batch.boundary_points[p0:p1],
        boundary_line_offsets=lo[l0 : l1 + 1] - p0,
        boundary_sample_offsets=np.array([0, l1 - l0]),
        sample_ids=(batch.sample_ids[i],),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(DEFAULT_DATA))
    ap.add_argument("--naive", type=int, default=40, help="samples for the naive full-grid loop")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    from cordriver.cli.eval import baseline_prediction
    from cordriver.errors import DataQualityWarning
    from cordriver.metrics import PROTOCOLS, OpenLoopBatch, evaluate
    from cordriver.scene import iter_samples
    from cordriver.sources.scenarionet import load_scenes

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        scenes = load_scenes(args.data)
    samples = [s for sc in scenes for s in iter_samples(sc)]
    preds = [baseline_prediction(s, "constant-velocity") for s in samples]
    xy, yaw = np.stack([p[0] for p in preds]), np.stack([p[1] for p in preds])
    t = time.perf_counter()
    batch = OpenLoopBatch.from_samples(samples, xy, yaw)
    t_batch = time.perf_counter() - t
    n = batch.num_samples
    try:
        import cv2  # type: ignore[import-not-found]  # noqa: F401

        use_cv2 = True
    except ImportError:
        use_cv2 = False
    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}; "
        f"{len(scenes)} scenes, {n} keyframes, {batch.num_agents} agent slots, "
        f"{len(batch.boundary_points)} boundary vertices"
    )
    print(f"building the batch from samples: {1e3 * t_batch / n:.3f} ms/sample")
    t = time.perf_counter()
    for p in PROTOCOLS.values():
        evaluate(batch, p)  # compile / load numba caches
    print(f"first calls (numba cache load or compile): {time.perf_counter() - t:.2f} s")
    print()
    print(
        f"{'protocol':<20}{'batched ms/sample':>18}{'samples/s':>12}"
        f"{'naive ms/sample':>17}{'ratio':>8}  flags"
    )
    valid = np.flatnonzero(batch.gt_valid.all(1))[: args.naive]
    for name, p in PROTOCOLS.items():
        best = np.inf
        for _ in range(args.repeat):
            t = time.perf_counter()
            r = evaluate(batch, p)
            best = min(best, time.perf_counter() - t)
        per = 1e3 * best / n
        line = f"{name:<20}{per:>18.3f}{n / best:>12.0f}"
        if p.geometry == "raster" and len(valid):
            t = time.perf_counter()
            ref = naive_flags(batch, p, valid, use_cv2)
            naive = 1e3 * (time.perf_counter() - t) / len(valid)
            ours = np.stack(
                [
                    np.stack([r.pred_agent[valid], r.gt_agent[valid]], 1),
                    np.stack([r.pred_curb[valid], r.gt_curb[valid]], 1),
                ],
                1,
            )
            same = np.array_equal(ref, ours)
            assert same, f"{name}: batched flags differ from the naive full-grid loop"
            drawer = "cv2" if use_cv2 else "own drawing"
            line += f"{naive:>17.1f}{naive / per:>8.0f}  equal on {len(valid)} ({drawer})"
        print(line)


if __name__ == "__main__":
    main()
