"""Where a checkpoint's predicted corridors lie against the logged path, per step.

For each stage-1 (or stage-2) checkpoint given, predicts (mode ``reference``) on held-out
synthetic scenes and prints per step (0.5 ... 3 s) the median rectangle width, length and
lateral centre ``y`` (ego frame, metres), the median logged ``y``, and the share of samples
whose logged position lies inside the step's rectangle. Used for the seed whose hard QP solved
no sample (README, "Tables I, II and III").

Usage::

    python bench/corridor_offsets.py report/runs/M2-*/checkpoints/last.ckpt [--scenes synthetic:12:10000]
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np


def offsets(checkpoint: str, scenes) -> dict:
    from cordriver.scene import iter_samples
    from cordriver.training import load_planner_checkpoint, predict_scenes

    module = load_planner_checkpoint(checkpoint)
    preds = predict_scenes(module.model, scenes, module.feature_config, mode="reference")
    samples = {s.sample_id: s for sc in scenes for s in iter_samples(sc)}
    C = np.array([np.asarray(p["corridor"]) for p in preds.values()])  # (S, 6, 5)
    F = np.array([np.asarray(samples[sid].ego_future)[:, :2] for sid in preds])  # (S, 6, 2)
    d = F - C[..., :2]
    cos, sin = np.cos(C[..., 2]), np.sin(C[..., 2])
    along, across = d[..., 0] * cos + d[..., 1] * sin, -d[..., 0] * sin + d[..., 1] * cos
    inside = (np.abs(along) <= C[..., 3] / 2) & (np.abs(across) <= C[..., 4] / 2)
    return {
        "samples": len(preds),
        "seed": module.hparams["train"].get("seed"),
        "width": np.median(C[..., 4], 0),
        "length": np.median(C[..., 3], 0),
        "centre_y": np.median(C[..., 1], 0),
        "logged_y": np.median(F[..., 1], 0),
        "inside_pct": 100 * inside.mean(0),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--scenes", default="synthetic:12:10000", help="held-out scenes (an input spec)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    import torch

    from cordriver.sources import read_inputs

    torch.set_num_threads(1)
    scenes = [r.scene for r in read_inputs([args.scenes])]
    fmt = lambda a, p=1: " ".join(f"{v:6.{p}f}" for v in a)  # noqa: E731
    for ck in args.checkpoints:
        o = offsets(ck, scenes)
        print(f"# {ck} (training seed {o['seed']}, {o['samples']} samples); steps 0.5 ... 3 s")
        print(f"  width (m)          {fmt(o['width'])}")
        print(f"  length (m)         {fmt(o['length'])}")
        print(f"  centre y (m)       {fmt(o['centre_y'])}")
        print(f"  logged y (m)       {fmt(o['logged_y'])}")
        print(f"  logged inside (%)  {fmt(o['inside_pct'], 0)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
