"""``cordriver experiment table1|table2|table3 --data INPUT... -o report/ [--quick]``: the paper's tables.

Trains what the table needs (stage-1 presets, stage 2 from ``M2``; checkpoints and feature
caches under ``report/`` are reused by later tables), predicts on the test scenes of a seeded
scene-level split, evaluates under each protocol (``cordriver``: the paper's numbers, and
``exact``) with bootstrap intervals, and writes ``report/<table>.md`` (the paper's layout),
``report/<table>.json`` and figures in ``report/figures/``. ``--quick`` is a tiny budget (a
few minutes on 2 cores) that runs a table end to end; its numbers say nothing about the method.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

from cordriver.cli._common import (
    add_overwrite_argument,
    add_quiet_argument,
    add_strict_argument,
    add_threads_argument,
    apply_threads,
    read_scenes_skipping,
    report_error,
)
from cordriver.cli._output import check_output
from cordriver.errors import CordriverError, InputError


def run(args) -> int:
    from cordriver import viz_experiments
    from cordriver._io import atomic_write_text
    from cordriver.experiments import (
        BUDGET_DEFAULT,
        BUDGET_QUICK,
        Experiment,
        report_markdown,
        run_table,
        seeds_report_markdown,
    )

    t0 = time.perf_counter()
    data = args.data or (["synthetic:10"] if args.quick else ["synthetic:40"])
    # runs/ and the feature caches are reused by design; the table's own files need --overwrite
    out = check_output(
        args.output,
        kind="folder",
        entries=(f"{args.table}.md", f"{args.table}.json"),
        inputs=[*data, *(args.val_data or []), *(args.test_data or [])],
        overwrite=args.overwrite,
    )
    apply_threads(args)
    progress = _Progress(args.table, args.quiet, runs=len(args.seeds or [None]))
    budget = BUDGET_QUICK if args.quick else BUDGET_DEFAULT
    overrides = {
        k: v
        for k, v in {
            "size": args.size,
            "features": args.features,
            "max_epochs": args.max_epochs,
            "stage2_epochs": args.stage2_epochs,
            "batch_size": args.batch_size,
            "limit_train_batches": args.limit_train_batches,
            "seed": args.seed,
            "stage2_fallback": args.stage2_fallback,
            "qp_gradient": args.qp_gradient,
            "smooth_mu": args.smooth_mu,
            "num_bootstrap": args.bootstrap,
            "protocols": tuple(args.protocol) if args.protocol else None,
        }.items()
        if v is not None
    }
    try:
        budget = dataclasses.replace(budget, **overrides)
        scenes, skipped = read_scenes_skipping(data, strict=args.strict)
        val = read_scenes_skipping(args.val_data, strict=args.strict)[0] if args.val_data else []
        test = read_scenes_skipping(args.test_data, strict=args.strict)[0] if args.test_data else []
        if val and not test:
            raise InputError("--val-data needs --test-data (without them the data is split by scene)")
        given = {}
        for item in args.stage1_checkpoint or []:
            preset, sep, path = item.partition("=")
            if not sep or not path:
                raise InputError(f"--stage1-checkpoint expects PRESET=PATH, got {item!r}")
            given[preset] = path
        label = (
            data
            + ([f"val: {' '.join(args.val_data)}"] if val else [])
            + ([f"test: {' '.join(args.test_data)}"] if test else [])
        )
        experiment = Experiment(
            scenes,
            out,
            budget,
            data_label=label,
            progress=progress,
            val_scenes=val,
            test_scenes=test,
            stage1_checkpoints=given,
        )
    except CordriverError as exc:
        progress.close()
        report_error(exc)
        return 1
    print(
        f"{args.table}: {len(scenes)} scenes ({len(skipped)} inputs skipped), split "
        f"{len(experiment.split['train'])} / {len(experiment.split.get('val', []))} / "
        f"{len(experiment.split['test'])} scenes, budget {'quick' if args.quick else 'default'}",
        flush=True,
    )
    seeds = args.seeds or [budget.seed]
    results = []
    try:
        for seed in seeds:
            if len(seeds) > 1:
                print(f"  seed {seed}", flush=True)
                experiment.budget = dataclasses.replace(budget, seed=seed)
            results.append(run_table(args.table, experiment))
            if len(seeds) > 1:
                stem = f"{args.table}-seed{seed}"
                atomic_write_text(out / f"{stem}.md", report_markdown(results[-1]))
                atomic_write_text(out / f"{stem}.json", json.dumps(results[-1].to_dict(), indent=1))
    except CordriverError as exc:
        report_error(exc)
        return 1
    finally:
        progress.close()
    result = results[0]
    md = report_markdown(result) if len(seeds) == 1 else seeds_report_markdown(results)
    md_path = atomic_write_text(out / f"{args.table}.md", md)
    doc = result.to_dict() if len(seeds) == 1 else {"seeds": seeds, "runs": [r.to_dict() for r in results]}
    json_path = atomic_write_text(out / f"{args.table}.json", json.dumps(doc, indent=1))
    figures = out / "figures"
    made = [viz_experiments.metric_bars(result, budget.protocols[0], figures / f"{args.table}_metrics.png")]
    qp_row = next((r.key for r in result.rows if r.mode != "reference"), None)
    if qp_row is not None:
        made.append(
            viz_experiments.corridor_samples(
                result,
                experiment.test_samples,
                experiment.test_scenes,
                qp_row,
                figures / f"{args.table}_corridors.png",
            )
        )
    if args.table == "table3":
        made.append(viz_experiments.gradient_curves(result, figures / "table3_gradients.png"))
    print(md)
    print(
        f"wrote {md_path}, {json_path} and {len([m for m in made if m])} figures in {figures} "
        f"in {time.perf_counter() - t0:.0f} s"
    )
    sys.stdout.flush()
    return 0


class _Progress:
    """The experiment's progress: a bar over the table's rows (one step per evaluated row) on
    stderr (-q silences it), each step (train, reuse, evaluate) a line on stdout."""

    def __init__(self, table: str, quiet: bool, runs: int = 1) -> None:
        from tqdm import tqdm

        from cordriver.experiments import table_num_rows

        total = runs * table_num_rows(table)  # one table per training seed
        self.bar = tqdm(total=total, unit="row", desc=table, file=sys.stderr, disable=quiet)

    def __call__(self, message: str) -> None:
        if message.startswith("evaluate "):
            self.bar.update(1)
        self.bar.write(f"  {message}", file=sys.stdout)

    def close(self) -> None:
        self.bar.close()


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "experiment",
        help="the paper's tables: train, predict, evaluate, tabulate (table1, table2, table3)",
        description=__doc__.split("\n\n")[1],
    )
    p.add_argument("table", choices=("table1", "table2", "table3"))
    p.add_argument(
        "--data",
        nargs="+",
        default=None,
        metavar="INPUT",
        help="ScenarioNet files, folders, globs; synthetic:N[:SEED] (default synthetic:40, quick synthetic:10)",
    )
    p.add_argument(
        "-o",
        "--output",
        "--output-dir",
        dest="output",
        default="report",
        help="report folder (runs and caches in it are reused)",
    )
    add_overwrite_argument(p, "TABLE.md / TABLE.json in the report folder")
    p.add_argument("--quick", action="store_true", help="tiny budget: end to end in a few minutes on 2 cores")
    p.add_argument("--size", default=None, help="planner size preset (tiny, cpu, gpu)")
    p.add_argument("--features", default=None, help="feature preset (tiny, default, ...)")
    p.add_argument("--max-epochs", type=int, default=None, help="stage-1 epochs")
    p.add_argument("--stage2-epochs", type=int, default=None, help="stage-2 epochs")
    p.add_argument(
        "--stage2-fallback",
        choices=("reference", "slack"),
        default=None,
        help="stage-2 samples the hard QP does not solve: imitated with the reference (paper) or with the "
        "slack solution",
    )
    p.add_argument(
        "--qp-gradient",
        choices=("hard", "smooth"),
        default=None,
        help="stage 2 of tables 1-2: the hard QP (paper) or the log-barrier QP's smooth gradient "
        "(table 3 always has both)",
    )
    p.add_argument(
        "--smooth-mu", type=float, default=None, help="barrier weight of the smooth QP (default 1e-2)"
    )
    p.add_argument(
        "--val-data", nargs="+", default=None, help="explicit validation inputs (with --test-data)"
    )
    p.add_argument(
        "--test-data", nargs="+", default=None, help="explicit test inputs: --data is then all training data"
    )
    p.add_argument(
        "--stage1-checkpoint",
        action="append",
        metavar="PRESET=PATH",
        help="use this stage-1 checkpoint for PRESET (M0, M1, M2, ego-mlp) instead of training it; "
        "it must have been trained on the --data scenes (repeatable)",
    )
    p.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help="training samples per optimizer step (default: the budget's)",
    )
    p.add_argument("--limit-train-batches", type=int, default=None, help="steps per epoch at most")
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed of the training (weights, dropout, shuffling) and of the bootstrap; the split has "
        "its own fixed seed (default: the budget's, 0)",
    )
    p.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        help="run the table once per training seed and add the spread over the seeds (overrides --seed)",
    )
    p.add_argument("--bootstrap", type=int, default=None, help="bootstrap resamples of the intervals")
    p.add_argument(
        "--protocol", action="append", default=None, help="protocol(s) (default cordriver and exact)"
    )
    add_threads_argument(p)
    add_quiet_argument(p)
    add_strict_argument(p)
    p.set_defaults(func=run)
