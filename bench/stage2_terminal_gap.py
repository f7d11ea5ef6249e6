"""How the gap ``L2(QP) - L2(reference)`` closes per stage-2 epoch, terminal weights learned or fixed.

One stage-1 M2 planner (``--size``, corridor ``--decoder``, default ``footprint``, trained on ``--train`` for ``--stage1-epochs``), then stage 2
twice from the same checkpoint: ``Stage2Config`` with the official QP (terminal yaw / speed
weights fixed at 1) and with ``qp={"learn_terminal_weights": True}`` (the same otherwise: T3-1,
``--qp-lr``). Per epoch, on the held-out ``--val`` scenes: the mean L2 of the trajectory ``L_imi``
sees (the QP's where it solved, else the reference: ``Stage2Config.fallback``), of the
reference, their gap, and the share of samples the hard QP solved; epoch 0 is before stage 2.
Beside them the weights ``R`` and the terminal weights at the end of the epoch. One stage-2 fit
per run (one optimizer, one schedule); the held-out row is computed at each epoch end.

Usage::

    python bench/stage2_terminal_gap.py -o out/terminal_gap [--train synthetic:40] [--val synthetic:10:5000]
        [--stage1-epochs 8] [--stage2-epochs 4] [--qp-lr 0.01] [--threads 1]
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time
import types
import warnings
from pathlib import Path


def _val_row(module, loader) -> dict[str, float]:
    """Sample-weighted means over the validation loader of ``stage2_terms`` without gradient."""
    import torch

    module.eval()
    tot = {"l2": 0.0, "l2_reference": 0.0, "qp_solved": 0.0, "n": 0.0}
    with torch.no_grad():
        for batch in loader:
            terms = module.stage2_terms(batch, with_grad=False)
            b = batch.num_samples
            tot["l2"] += float(terms["l2"]) * b
            tot["l2_reference"] += float(terms["l2_reference"]) * b
            tot["qp_solved"] += float(terms["qp_solved"])
            tot["n"] += b
    n = max(tot["n"], 1.0)
    row = {"l2": tot["l2"] / n, "l2_reference": tot["l2_reference"] / n, "solved": tot["qp_solved"] / n}
    row["gap"] = row["l2"] - row["l2_reference"]
    return row


def _weights(module) -> dict[str, list[float]]:
    return {
        "log_r": module.qp.log_r.detach().tolist(),
        "terminal": module.qp.terminal_weights.detach().tolist(),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--out", required=True, help="output folder (caches, checkpoints)")
    ap.add_argument("--train", default="synthetic:40")
    ap.add_argument("--val", default="synthetic:10:5000")
    ap.add_argument("--size", default="tiny", choices=("tiny", "cpu"))
    ap.add_argument(
        "--decoder",
        default="footprint",
        choices=("official", "anchored", "footprint"),
        help="corridor decoder (CorridorHeadConfig.decoder; official corridors of a small budget rarely "
        "hold the car, so the hard QP solves almost nothing and the gap stays 0)",
    )
    ap.add_argument("--stage1-epochs", type=int, default=8)
    ap.add_argument("--stage2-epochs", type=int, default=4)
    ap.add_argument("--qp-lr", type=float, default=1e-2)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    import logging

    import torch

    import cordriver
    from cordriver.model.config import FEATURES_DEFAULT, FEATURES_TINY, PLANNER_PRESETS, TRAIN_M2
    from cordriver.model.data import CorridorSource
    from cordriver.training import PlannerDataModule, Stage1Module, fit_stage1
    from cordriver.training.stage2 import Stage2Config, Stage2Module

    logging.getLogger("pytorch_lightning").setLevel(logging.ERROR)
    logging.getLogger("lightning").setLevel(logging.ERROR)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    t0 = time.perf_counter()
    features = FEATURES_TINY if args.size == "tiny" else FEATURES_DEFAULT
    dm = PlannerDataModule(
        [args.train],
        out / "cache",
        features,
        CorridorSource("compute"),
        val_data=[args.val],
        batch_size=args.batch_size,
    )
    train = dataclasses.replace(TRAIN_M2, max_epochs=args.stage1_epochs)
    planner = PLANNER_PRESETS[args.size]
    planner = dataclasses.replace(
        planner, corridor=dataclasses.replace(planner.corridor, decoder=args.decoder)
    )
    stage1 = Stage1Module.create(train, planner, features)
    fit_stage1(stage1, dm, out / "stage1", enable_progress_bar=False)
    t1 = time.perf_counter()
    dm.setup("fit")
    rows = {}
    for name, qp in (("fixed", {}), ("learned", {"learn_terminal_weights": True})):
        config = Stage2Config(max_epochs=args.stage2_epochs, qp_lr=args.qp_lr, qp=qp)
        module = Stage2Module.from_stage1(stage1, config)
        history = [{"epoch": 0, **_val_row(module, dm.val_dataloader()), **_weights(module)}]

        def epoch_end(self, history=history, base=module.on_train_epoch_end):
            base()  # the module's own epoch summary (epoch_history), then the held-out row
            history.append({"epoch": len(history), **_val_row(self, dm.val_dataloader()), **_weights(self)})
            self.train()

        module.on_train_epoch_end = types.MethodType(epoch_end, module)
        fit_stage1(module, dm, out / f"stage2-{name}", enable_progress_bar=False)
        rows[name] = history
    t2 = time.perf_counter()
    print(
        f"Stage-2 gap per epoch (bench/stage2_terminal_gap.py): stage 1 M2 {args.size} on {args.train}, "
        f"{args.stage1_epochs} epochs ({len(dm.train_set)} samples), corridor decoder {args.decoder}; stage 2 T3-1, qp_lr {args.qp_lr}, "
        f"{args.stage2_epochs} epochs, batch {args.batch_size}; val {args.val} ({len(dm.val_set)} samples); "
        f"cordriver {cordriver.__version__}, torch {torch.__version__}, {platform.machine()}, "
        f"threads {args.threads}; stage 1 {t1 - t0:.0f} s, stage 2 {t2 - t1:.0f} s"
    )
    print()
    print(
        "| terminal weights | epoch | val L2 QP (m) | val L2 reference (m) | gap (m) | hard QP solved "
        "| R | terminal (yaw, speed) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, history in rows.items():
        for r in history:
            R = ", ".join(f"{torch.tensor(v).exp():.3f}" for v in r["log_r"])
            tw = ", ".join(f"{v:.3f}" for v in r["terminal"])
            print(
                f"| {name} | {r['epoch']} | {r['l2']:.3f} | {r['l2_reference']:.3f} | {r['gap']:+.3f} "
                f"| {100 * r['solved']:.1f} % | {R} | {tw} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
