"""The real-scene train / test split of the README's tables (issue 27 item 5).

Every scene file (or AV2 log folder) of the shared data folders, per folder: sorted by the
SHA-256 of its name, the first quarter (at least one) is test, the rest train; then any file
holding a scenario id that a test file holds too (one scenario in two formats) moves to test,
so no scenario is in both. Writes ``OUT/train.args`` and ``OUT/test.args`` (one line of paths
each, for ``cordriver experiment --data ... $(cat OUT/train.args) --test-data ... $(cat
OUT/test.args)``) and ``OUT/split.json`` (the lists and each file's scenario ids); prints the
counts per folder. An existing output file is not replaced unless ``--overwrite``.

Usage::

    python bench/real_split.py --data-dir ../shared/data -o split/
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import warnings
from pathlib import Path

FOLDERS = (
    "nuscenes-mini-scenarionet",
    "waymo-scenarionet",
    "waymo-scenarionet-more",
    "waymo-proto",
    "waymo-json",
    "argoverse2",
    "commonroad-ngsim",
)


def split(data_dir: Path) -> dict:
    from cordriver.sources.inputs import expand_inputs

    folder_of, ids = {}, {}
    for folder in FOLDERS:
        refs = expand_inputs([str(data_dir / folder)])
        for path in sorted({getattr(r, "path", None) or r.key.split("#")[0] for r in refs}):
            folder_of[path] = folder
    for path in folder_of:
        for ref in expand_inputs([path]):
            ids.setdefault(path, []).append(str(ref.load().scene_id))
    test: set[str] = set()
    for folder in FOLDERS:
        paths = sorted(
            (p for p in ids if folder_of[p] == folder),
            key=lambda p: hashlib.sha256(Path(p).name.encode()).hexdigest(),
        )
        test.update(paths[: max(1, round(len(paths) / 4))] if paths else [])
    while True:
        test_ids = {i for p in test for i in ids[p]}
        moved = {p for p in ids if p not in test and set(ids[p]) & test_ids}
        if not moved:
            break
        test |= moved
    train = [p for p in ids if p not in test]
    return {"train": train, "test": sorted(test), "ids": ids, "folder": folder_of}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, default=Path("../shared/data"))
    ap.add_argument("-o", "--output", type=Path, required=True)
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args()
    files = [args.output / n for n in ("train.args", "test.args", "split.json")]
    if not args.overwrite and any(f.exists() for f in files):
        print(f"real_split: {args.output} already has a split (--overwrite replaces it)", file=sys.stderr)
        return 2
    warnings.simplefilter("ignore")
    s = split(args.data_dir)
    args.output.mkdir(parents=True, exist_ok=True)
    files[0].write_text(" ".join(s["train"]) + "\n")
    files[1].write_text(" ".join(s["test"]) + "\n")
    files[2].write_text(json.dumps({k: s[k] for k in ("train", "test", "ids")}, indent=1))
    for folder in FOLDERS:
        n_test = sum(1 for p in s["test"] if s["folder"][p] == folder)
        n_all = sum(1 for p in s["ids"] if s["folder"][p] == folder)
        print(f"{folder}: {n_all - n_test} train, {n_test} test")
    print(
        f"real scenes: {sum(len(s['ids'][p]) for p in s['train'])} train, {sum(len(s['ids'][p]) for p in s['test'])} test"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
