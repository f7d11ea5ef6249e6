"""The nuScenes-dataroot input of the commands (``--source nuscenes --dataroot DIR ...``)."""

from __future__ import annotations

import warnings
from collections.abc import Iterator

from cordriver.errors import DataQualityWarning, InputError
from cordriver.sources.nuscenes import NuScenesReader, NuScenesScene


def add_nuscenes_arguments(parser) -> None:
    """Add ``--source``, ``--dataroot``, ``--version``, ``--split`` and ``--can-bus`` to an argparse parser."""
    g = parser.add_argument_group("nuScenes dataroot input (with --source nuscenes, instead of INPUT files)")
    from cordriver.cli._common import AUTO_SOURCE, source_help

    g.add_argument(
        "--source",
        default=AUTO_SOURCE,
        metavar="NAME",
        help=source_help(dataroot=True) + " (nuscenes: read --dataroot instead of INPUT)",
    )
    g.add_argument("--dataroot", default=None, help="nuScenes folder holding <version>/ and maps/expansion/")
    g.add_argument(
        "--version",
        dest="nuscenes_version",
        default="v1.0-trainval",
        help="nuScenes version (default v1.0-trainval)",
    )
    g.add_argument(
        "--split",
        default=None,
        help="devkit split (mini_train, mini_val, train, val, test, ...); default all scenes",
    )
    g.add_argument(
        "--can-bus",
        default=None,
        help="CAN bus folder (default: <dataroot>/can_bus or <dataroot>/../can_bus if present)",
    )


def nuscenes_refs_from_args(args) -> list:
    """``--source nuscenes --dataroot DIR [--version V] [--split S] [--can-bus C]`` as scene refs
    (:class:`cordriver.sources.nuscenes.NuScenesRef`), for the commands whose inputs are refs
    (``info``, ``eval``, ``train``, ``predict``, ``closedloop``).

    Raises:
        InputError: no ``--dataroot``, or INPUT files given as well.
        SourceReadError: missing dataroot, version, table or map expansion.
    """
    from cordriver.sources.nuscenes import dataroot_refs

    if not args.dataroot:
        raise InputError("--source nuscenes needs --dataroot DIR")
    given = list(getattr(args, "inputs", None) or []) + list(getattr(args, "data", None) or [])
    if given:
        raise InputError(f"--source nuscenes reads --dataroot; do not give INPUT files too (got {given})")
    return dataroot_refs(args.dataroot, args.nuscenes_version, args.split, args.can_bus)


def nuscenes_scenes_from_args(args) -> Iterator[NuScenesScene] | None:
    """The scenes named by :func:`add_nuscenes_arguments`' options, or None when ``--source`` is not nuscenes.

    Tables are read and map expansions checked before the first scene is yielded; quirk
    warnings are not shown (they stay in ``Scene.warnings``).

    Raises:
        InputError: ``--source nuscenes`` without ``--dataroot``, or INPUT files given as well.
        SourceReadError: missing dataroot, version, table or map expansion.
    """
    if getattr(args, "source", "files") != "nuscenes":
        return None
    if not args.dataroot:
        raise InputError("--source nuscenes needs --dataroot DIR")
    if getattr(args, "inputs", None):
        raise InputError(
            f"--source nuscenes reads --dataroot; do not give INPUT files too (got {args.inputs})"
        )
    reader = NuScenesReader(args.dataroot, args.nuscenes_version, can_bus=args.can_bus)
    names = reader.scene_names(args.split)
    if not names:
        raise InputError(f"no scenes of split {args.split!r} in {reader.tables.table_dir}")
    reader.check_maps(names)

    def quiet_scenes() -> Iterator[NuScenesScene]:
        # Like the other CLI inputs: quirk notes stay in Scene.warnings instead of stderr.
        for n in names:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DataQualityWarning)
                scene = reader.read_scene(n)
            yield scene

    return quiet_scenes()
