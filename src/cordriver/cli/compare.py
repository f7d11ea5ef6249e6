"""``cordriver compare A B``: per-step IoU and area ratio of two corridor sets (ours or VAD ``gt_corridor``)."""

from __future__ import annotations

from cordriver.cli._common import (
    add_overwrite_argument,
    add_threads_argument,
    apply_threads,
    err,
    format_table,
    report_error,
)
from cordriver.cli._output import check_output
from cordriver.errors import CordriverError

COLUMNS = (
    "step",
    "n",
    "iou_mean",
    "iou_p10",
    "iou_median",
    "iou_p90",
    "iou_ge_0.5",
    "area_ratio_p10",
    "area_ratio_median",
    "area_ratio_p90",
    "center_dist_median_m",
)


def _fmt(value) -> str:
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def run(args) -> int:
    import json

    from cordriver._io import atomic_write_text
    from cordriver.export.compare import compare_corridors
    from cordriver.export.vad import load_corridor_set

    if args.output:
        check_output(args.output, inputs=[args.a, args.b], overwrite=args.overwrite)
    apply_threads(args, uses_torch=False)
    try:
        a = load_corridor_set(args.a, layout=args.layout)
        b = load_corridor_set(args.b, layout=args.layout)
        result = compare_corridors(a, b)
    except CordriverError as exc:
        report_error(exc)
        return 1
    print(f"A: {args.a} ({a.num_samples} samples)  B: {args.b} ({b.num_samples} samples)")
    print(
        f"matched {result.num_matched}, only in A {len(result.only_a)}, only in B {len(result.only_b)}; area ratio = area(A) / area(B)"
    )
    if result.num_matched == 0:
        err("error: no sample is in both sets (keys are sample tokens)")
        return 1
    rows = [*result.per_step(), {**result.overall(), "step": "all"}]
    print(format_table(COLUMNS, [[_fmt(r.get(c, "-")) for c in COLUMNS] for r in rows]))
    if args.output:
        doc = {
            "a": str(args.a),
            "b": str(args.b),
            "matched": result.num_matched,
            "only_a": len(result.only_a),
            "only_b": len(result.only_b),
            "per_step": result.per_step(),
            "overall": result.overall(),
        }
        atomic_write_text(args.output, json.dumps(doc, indent=2))
        print(f"wrote {args.output}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "compare",
        help="compare two corridor sets: per-step IoU and area ratio",
        description="Compare corridors sample by sample (matched by sample token). Each input is a cordriver "
        "annotation file or a VAD-style info pickle (.pkl) with gt_corridor, e.g. the official CorDriver release.",
    )
    p.add_argument("a", help="corridor set A (annotation file or .pkl with gt_corridor)")
    p.add_argument("b", help="corridor set B")
    p.add_argument(
        "--layout",
        choices=("official", "heading"),
        default="official",
        help="gt_corridor layout of .pkl inputs",
    )
    p.add_argument(
        "-o",
        "--output",
        "--json",
        dest="output",
        metavar="JSON",
        help="also write the statistics as JSON here",
    )
    add_overwrite_argument(p)
    add_threads_argument(p)
    p.set_defaults(func=run)
