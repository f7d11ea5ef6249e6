"""What the future in the ego status was worth: constant velocity and constant turn rate with the
ego status of version 0.1 (which read the pose at t0 + 0.5 s) and with the causal one.

The rule of version 0.1 is reproduced here only to measure it (``leaky_ego_status``: speed the mean
of the keyframe intervals before and after t0, acceleration their change, yaw rate their mean
heading change); the library's :func:`cordriver.scene.ego_status` uses t0 and the past only.
Both baselines are evaluated on the same samples under the ``exact`` protocol (L2 at 1, 2, 3 s
and Avg., 95 % bootstrap intervals over samples).

Usage::

    python bench/causal_ego_status.py [--synthetic 20] [--data ../shared/data/nuscenes-mini-scenarionet ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import warnings

import numpy as np


def leaky_ego_status(scene, keyframe: int) -> tuple[float, float, float]:
    """The ego status of version 0.1 (reads the keyframe after t0); for this measurement only."""
    from cordriver.scene import wrap_angle

    kf, ok, t = scene.keyframes, scene.ego.valid, scene.timestamps_s
    here = int(kf[keyframe])
    prev = int(kf[keyframe - 1]) if keyframe > 0 and ok[kf[keyframe - 1]] else None
    nxt = int(kf[keyframe + 1]) if keyframe + 1 < len(kf) and ok[kf[keyframe + 1]] else None

    def interval(a, b):
        dt = float(t[b] - t[a])
        d = scene.ego.poses[b, :2] - scene.ego.poses[a, :2]
        return float(np.hypot(*d) / dt), float(wrap_angle(scene.ego.poses[b, 2] - scene.ego.poses[a, 2]) / dt)

    spans = [(a, b) for a, b in ((prev, here), (here, nxt)) if a is not None and b is not None]
    if not spans:
        return float(np.hypot(*scene.ego.velocity[here])), 0.0, 0.0
    rates = [interval(a, b) for a, b in spans]
    accel = (rates[1][0] - rates[0][0]) / (0.5 * float(t[nxt] - t[prev])) if len(rates) == 2 else 0.0
    return float(np.mean([r[0] for r in rates])), accel, float(np.mean([r[1] for r in rates]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--synthetic", type=int, default=20, help="synthetic scenes (seeds 10000...)")
    ap.add_argument("--data", nargs="*", default=[], help="more inputs, reported as one set each")
    ap.add_argument("--bootstrap", type=int, default=1000)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    import cordriver
    from cordriver.metrics import EXACT, OpenLoopBatch, evaluate, summarize
    from cordriver.metrics.baselines import baseline_prediction
    from cordriver.scene import iter_samples
    from cordriver.sources import read_inputs

    sets = {f"synthetic:{args.synthetic}:10000": [f"synthetic:{args.synthetic}:10000"]}
    sets.update({d: [d] for d in args.data})
    print(
        f"cordriver {cordriver.__version__}, numpy {np.__version__}, python {platform.python_version()}; "
        f"protocol exact, {args.bootstrap} bootstrap resamples"
    )
    print()
    print("| data | samples | baseline | ego status | L2 1s | L2 2s | L2 3s | L2 Avg. [95 % CI] |")
    print("|---|---|---|---|---|---|---|---|")
    for label, inputs in sets.items():
        causal, leaky = [], []
        for res in read_inputs(inputs, strict=False):
            if not res.ok:
                continue
            for s in iter_samples(res.scene, full_future_only=True):
                v, a, w = leaky_ego_status(res.scene, s.keyframe)
                causal.append(s)
                leaky.append(dataclasses.replace(s, speed_mps=v, accel_mps2=a, yaw_rate_radps=w))
        for name in ("constant-velocity", "constant-turn-rate"):
            for rule, samples in (("v0.1 (reads t0 + 0.5 s)", leaky), ("causal", causal)):
                xy = np.stack([baseline_prediction(s, name)[0] for s in samples])
                yaw = np.stack([baseline_prediction(s, name)[1] for s in samples])
                summary = summarize(
                    evaluate(OpenLoopBatch.from_samples(samples, xy, yaw), EXACT),
                    num_bootstrap=args.bootstrap,
                ).to_dict()
                v = summary["values"]["l2"]
                lo, hi = summary["ci_low"]["l2"]["avg"], summary["ci_high"]["l2"]["avg"]
                print(
                    f"| {label} | {len(samples)} | {name} | {rule} | {v['1s']:.3f} | {v['2s']:.3f} | {v['3s']:.3f} | "
                    f"{v['avg']:.3f} [{lo:.3f}, {hi:.3f}] |"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
