"""Figures of ``cordriver experiment``: metric bars, corridors on samples, gradient-norm curves."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cordriver import viz  # noqa: E402


def metric_bars(result, protocol: str, path: str | Path) -> Path:
    """Avg. L2, ACR and CCR of every row with their bootstrap intervals."""
    fig, axes = plt.subplots(1, 3, figsize=(12.0, 3.6))
    labels = [r.label for r in result.rows]
    for ax, (metric, unit) in zip(axes, (("l2", "m"), ("acr", "%"), ("ccr", "%")), strict=True):
        vals, lo, hi = [], [], []
        for r in result.rows:
            s = r.summaries[protocol]
            v = s["values"][metric]["avg"]
            vals.append(np.nan if v is None else v)
            a, b = s["ci_low"][metric]["avg"], s["ci_high"][metric]["avg"]
            lo.append(np.nan if a is None else a)
            hi.append(np.nan if b is None else b)
        vals, lo, hi = np.array(vals, float), np.array(lo, float), np.array(hi, float)
        err = np.stack([np.nan_to_num(vals - lo), np.nan_to_num(hi - vals)])
        ax.bar(np.arange(len(vals)), np.nan_to_num(vals), yerr=err, capsize=3, color="#4c72b0")
        ax.set_xticks(np.arange(len(vals)), labels, rotation=30, ha="right", fontsize=8)
        ax.set_title(f"{metric.upper()} Avg. ({unit}), {protocol}", fontsize=9)
    fig.suptitle(
        f"{result.name}: {result.num_test_samples} test samples, 95 % bootstrap intervals", fontsize=9
    )
    fig.tight_layout()
    return viz.save_figure(fig, path)


def corridor_samples(result, samples, scenes, row_key: str, path: str | Path, num: int = 3) -> Path | None:
    """Predicted (and refined) vs annotated corridors with the reference and optimized trajectories.

    Picks the ``num`` test samples where the QP moved the trajectory most; ``scenes`` are the
    test scenes (the annotation re-cuts each sample with its own ``T_ego`` window).
    """
    from cordriver.corridor import PAPER, annotate_samples, sample_config
    from cordriver.errors import CordriverError
    from cordriver.scene import make_sample

    by_id = {sc.scene_id: sc for sc in scenes}

    preds = result.predictions.get(row_key, {})
    cands = [s for s in samples if s.sample_id in preds and "reference" in preds[s.sample_id]]
    if not cands:
        return None
    moved = [
        float(np.abs(preds[s.sample_id]["trajectory"] - preds[s.sample_id]["reference"]).max()) for s in cands
    ]
    pick = [cands[i] for i in np.argsort(moved)[::-1][:num]]
    fig, axes = plt.subplots(1, len(pick), figsize=(5.0 * len(pick), 6.0), squeeze=False)
    for ax, s in zip(axes[0], pick, strict=True):
        entry = preds[s.sample_id]
        viz.draw_sample(ax, s)
        annotated = None
        try:
            res = annotate_samples([make_sample(by_id[s.scene_id], s.keyframe, sample_config(PAPER))], PAPER)
            annotated = np.where(res.valid[0][:, None], res.corridor[0], np.nan)
        except (CordriverError, KeyError):
            annotated = None
        for corridor, color, style, label in (
            (annotated, "#2ca02c", "--", "annotated corridor"),
            (entry.get("corridor"), "#1f77b4", "-", "predicted corridor"),
            (entry.get("corridor_refined"), "#9467bd", ":", "refined corridor"),
        ):
            if corridor is None:
                continue
            for k, box in enumerate(corridor):
                if np.isfinite(box).all():
                    viz.draw_box(
                        ax,
                        box,
                        color,
                        alpha=0.9,
                        fill=False,
                        lw=1.0,
                        ls=style,
                        label=label if k == 0 else None,
                    )
        for xy, color, label in (
            (entry["reference"], "#ff7f0e", "reference"),
            (entry["trajectory"], "#d62728", "optimized (QP)"),
        ):
            p = viz.to_plot(np.concatenate([[[0.0, 0.0]], xy]))
            ax.plot(p[:, 0], p[:, 1], "s-", color=color, ms=3, lw=1.2, label=label, zorder=6)
        ax.set_title(f"{s.sample_id}: QP status {int(entry.get('qp_status', -1))}", fontsize=8)
        ax.legend(loc="lower left", fontsize=6)
    fig.tight_layout()
    return viz.save_figure(fig, path)


def gradient_curves(result, path: str | Path) -> Path | None:
    """Per-step L_imi gradient norms reaching weights, corridor and trajectory, per Table III setting."""
    if not result.grad_history:
        return None
    fig, axes = plt.subplots(1, 3, figsize=(13.0, 3.6), sharex=True)
    for key, history in result.grad_history.items():
        if not history:
            continue
        steps = np.array([r["step"] for r in history])
        for ax, name in zip(axes, ("weights", "corridor", "trajectory"), strict=True):
            ax.plot(
                steps, [r[name] for r in history], lw=0.9, label=key, ls="--" if key.endswith("s") else "-"
            )
    for ax, name in zip(axes, ("weights", "corridor", "trajectory"), strict=True):
        ax.set_title(f"‖dL_imi / d {name}‖ per step", fontsize=9)
        ax.set_yscale("log")
        ax.set_xlabel("training step")
    axes[-1].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return viz.save_figure(fig, path)


__all__ = ["corridor_samples", "gradient_curves", "metric_bars"]
