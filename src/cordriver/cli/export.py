"""``cordriver export vad --infos INFOS.pkl --annotations FILE -o OUT.pkl``: corridors into VAD info files."""

from __future__ import annotations

from cordriver.cli._common import add_overwrite_argument, add_threads_argument, apply_threads, report_error
from cordriver.cli._output import check_output
from cordriver.errors import CordriverError


def run_vad(args) -> int:
    from cordriver.export.vad import export_vad, load_corridor_set, read_infos, write_infos_atomic

    out = check_output(args.output, inputs=[args.infos, args.annotations], overwrite=args.overwrite)
    apply_threads(args, uses_torch=False)
    try:
        infos = read_infos(args.infos)
        corridors = load_corridor_set(args.annotations)
        data, report = export_vad(infos, corridors, layout=args.layout, missing=args.missing)
        write_infos_atomic(data, out, protect=[args.infos, args.annotations])
    except CordriverError as exc:
        report_error(exc)
        return 1
    for line in report.lines():
        print(line)
    print(f"wrote {out}")
    return 3 if report.num_missing and args.missing == "zeros" and args.strict else 0


def register(subparsers) -> None:
    p = subparsers.add_parser("export", help="write corridors into other pipelines' files")
    sub = p.add_subparsers(dest="target", metavar="TARGET", required=True)
    v = sub.add_parser(
        "vad",
        help="add gt_corridor (LiDAR frame) to every record of a VAD-style nuScenes info pickle",
        description="Add gt_corridor, (6, 5) per sample in the LiDAR BEV frame, and gt_corridor_mask to every "
        "record of a VAD / CorDriver info pickle, matched by sample token. The input is never modified. "
        "Exit status: 0 done, 1 error, 3 with --strict when records had no annotation.",
    )
    v.add_argument(
        "--infos", required=True, help="VAD-style info pickle (e.g. vad_nuscenes_infos_temporal_val.pkl)"
    )
    v.add_argument(
        "--annotations",
        required=True,
        help="cordriver annotation file (cordriver annotate --source nuscenes)",
    )
    v.add_argument("-o", "--output", required=True, help="output pickle (must differ from --infos)")
    v.add_argument(
        "--layout",
        choices=("official", "heading"),
        default="official",
        help="official: [cx, cy, theta, w, l] as the official code reads it (default); heading: [cx, cy, yaw, length, width]",
    )
    v.add_argument(
        "--missing",
        choices=("zeros", "drop", "error"),
        default="zeros",
        help="records without annotation: zeros with an all-False mask (default), drop them, or fail",
    )
    v.add_argument("--strict", action="store_true", help="exit with status 3 when records had no annotation")
    add_overwrite_argument(v)
    add_threads_argument(v)
    v.set_defaults(func=run_vad)
