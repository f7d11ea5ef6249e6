"""How much of the 3 s future the past decides, on the default and the reactive synthetic families.

Prints, per family and per group (road kind for the default family, event kind and outcome for
the reactive one), the share of samples (keyframes with a full 3 s future) whose logged future
departs from a constant-acceleration extrapolation of the past by more than 1 m at some future
keyframe (:mod:`cordriver.metrics.predictability`); for the reactive family also the share of
samples whose t0 lies before the event's onset with the onset inside the 3 s future; and the
generation speed of both families (scenes/s, one process).

    PYTHONPATH=src python bench/synthetic_predictability.py --num 200 --seed 0
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cordriver.metrics.predictability import departure_shares
from cordriver.scene import iter_samples
from cordriver.sources.synthetic import generate_scene, road_kind
from cordriver.sources.synthetic_reactive import generate_reactive


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num", type=int, default=200, help="scenes per family")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    args = ap.parse_args()
    seeds = range(args.seed, args.seed + args.num)

    t = time.perf_counter()
    default = [generate_scene(s) for s in seeds]
    t_default = time.perf_counter() - t
    t = time.perf_counter()
    reactive = [generate_reactive(s) for s in seeds]
    t_reactive = time.perf_counter() - t

    rows = []
    samples = [sm for sc in default for sm in iter_samples(sc, full_future_only=True)]
    kind_of = {sc.scene_id: road_kind(sc) for sc in default}
    for g in departure_shares(samples, lambda s: kind_of[s.scene_id]).values():
        rows.append(("synthetic", g.group, g.num_samples, g.num_departing, g.share))
    by_id, onset_in_future = {}, {}
    rsamples = []
    for sc, ev in reactive:
        for sm in iter_samples(sc, full_future_only=True):
            by_id[sm.sample_id] = ev.kind
            rsamples.append(sm)
            t0 = sm.timestamp_s
            hit = ev.onset_s is not None and t0 < ev.onset_s <= t0 + 3.0 + 1e-9
            onset_in_future.setdefault(ev.kind, []).append(hit)
            onset_in_future.setdefault("all", []).append(hit)
    for g in departure_shares(rsamples, lambda s: by_id[s.sample_id]).values():
        rows.append(("synthetic-reactive", g.group, g.num_samples, g.num_departing, g.share))
    outcome_of = {}
    for sc, ev in reactive:
        for k in range(sc.num_keyframes):
            outcome_of[f"{sc.scene_id}/{k}"] = f"{ev.kind}/{ev.outcome}"
    for g in departure_shares(rsamples, lambda s: outcome_of[s.sample_id]).values():
        if g.group != "all":
            rows.append(("synthetic-reactive", g.group, g.num_samples, g.num_departing, g.share))

    print(
        f"{args.num} scenes per family, seeds {args.seed}..{args.seed + args.num - 1}; departs: > 1 m from CA at some step"
    )
    print(
        f"{'family':<20} {'group':<28} {'samples':>8} {'depart':>7} {'share':>6} {'onset in (t0, t0+3]':>20}"
    )
    for fam, group, n, d, share in rows:
        onset = ""
        if fam == "synthetic-reactive" and group in onset_in_future:
            onset = f"{np.mean(onset_in_future[group]):.3f}"
        print(f"{fam:<20} {group:<28} {n:>8} {d:>7} {share:>6.3f} {onset:>20}")
    attempts = np.array([ev.attempt for _, ev in reactive])
    missing = sum(ev.outcome == "none" for _, ev in reactive)
    print(
        f"reactive: {missing} scenes without their event; redraws per scene mean {attempts.mean():.2f}, max {attempts.max()}"
    )
    print(
        f"generation: default {args.num / t_default:.1f} scenes/s ({default[0].duration_s:.0f} s scenes), "
        f"reactive {args.num / t_reactive:.1f} scenes/s ({reactive[0][0].duration_s:.0f} s scenes); "
        f"reactive / default time per scene {t_reactive / t_default:.2f}"
    )


if __name__ == "__main__":
    main()
