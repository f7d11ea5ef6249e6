"""The outputs of ``experiment``, ``eval``, ``closedloop`` and ``annotate``, read back for the report.

:func:`find_runs` turns the paths a user gives (run folders or files) into typed runs, by
content, not by name: a ``closedloop.json`` (``scenarios`` + ``aggregate``), an experiment
``table*.json`` (``table`` + ``rows``), an ``eval -o`` JSON (``protocols`` + ``num_samples``)
and an annotation file's ``.summary.json`` (``format: cordriver.corridors``). Each run keeps
the folder it came from, so the figures and animations beside it can be found.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from cordriver.errors import InputError, SourceReadError

ANNOTATION_FORMAT = "cordriver.corridors"


@dataclass(frozen=True)
class ExperimentRun:
    """One ``cordriver experiment`` table.

    Attributes:
        path: the ``table*.json``. data: its content (:meth:`cordriver.experiments.TableResult.to_dict`).
        figures: the PNGs of this table in ``figures/`` beside it (``<table>_*.png``), sorted.
    """

    path: Path
    data: dict
    figures: tuple[Path, ...] = ()

    @property
    def name(self) -> str:
        return f"{self.data['table']} ({self.path.parent.name or self.path.parent})"


@dataclass(frozen=True)
class OpenLoopRun:
    """One ``cordriver eval -o`` JSON (per-sample values need ``--per-sample``).

    Attributes:
        path: the JSON. data: its content.
    """

    path: Path
    data: dict

    @property
    def name(self) -> str:
        return f"{self.data.get('predictions', '?')} ({self.path.name})"

    @property
    def has_per_sample(self) -> bool:
        return bool(self.data.get("per_sample"))


@dataclass(frozen=True)
class ClosedLoopRun:
    """One ``cordriver closedloop`` output folder.

    Attributes:
        path: the ``closedloop.json``. data: its content.
        animations: ``(scene_id, agents) -> file`` of the animations that exist on disk.
    """

    path: Path
    data: dict
    animations: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.data.get('planner', '?')} ({self.path.parent.name or self.path.parent})"


@dataclass(frozen=True)
class AnnotationRun:
    """One ``cordriver annotate`` output: the Parquet file and its summary.

    Attributes:
        path: the Parquet file (it may be absent; then only the summary is shown).
        summary: the ``.summary.json`` content.
    """

    path: Path
    summary: dict

    @property
    def name(self) -> str:
        return self.path.name


Run = ExperimentRun | OpenLoopRun | ClosedLoopRun | AnnotationRun


def _read_json(path: Path) -> object:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SourceReadError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceReadError(path, f"cannot be read ({type(exc).__name__})") from None
    except json.JSONDecodeError as exc:
        raise SourceReadError(path, f"not JSON ({exc.msg} at line {exc.lineno})") from None


def _animations(path: Path, data: dict) -> dict:
    """Animation files of a closed-loop run: as recorded, else under ``animations/`` beside the JSON.

    ``closedloop`` records the paths as it wrote them (relative to its working folder when
    ``-o`` was relative), so a recorded path that does not exist is looked up by name in the
    run's own ``animations/`` folder.
    """
    out = {}
    for recorded in data.get("animations", []):
        p = Path(recorded)
        if not p.is_file():
            p = path.parent / "animations" / p.name
        if not p.is_file():
            continue
        scene_id, _, agents = p.stem.rpartition("_")
        if scene_id:
            out[(scene_id, agents)] = p
    return out


def _check(path: Path, ok: bool, what: str) -> None:
    if not ok:
        raise SourceReadError(path, f"unexpected content: {what}")


def _validate(path: Path, run: Run) -> Run:
    """The fields the report reads exist (a file of another version fails here, naming the file)."""
    if isinstance(run, ClosedLoopRun):
        for s in run.data["scenarios"]:
            _check(
                path,
                isinstance(s, dict) and {"scene_id", "agents", "nuplan"} <= s.keys(),
                "a scenario without scene_id, agents or nuplan",
            )
        _check(path, all("score" in v for v in run.data["aggregate"].values()), "an aggregate without score")
    elif isinstance(run, ExperimentRun):
        protocols = run.data.get("budget", {}).get("protocols")
        _check(path, bool(protocols), "no budget.protocols")
        for r in run.data["rows"]:
            _check(
                path,
                isinstance(r, dict) and set(protocols) <= set(r.get("summaries", {})),
                f"a row without summaries for {protocols}",
            )
    elif isinstance(run, OpenLoopRun):
        for name, p in run.data["protocols"].items():
            _check(
                path, {"values", "ci_low", "ci_high"} <= set(p), f"protocol {name} without values / intervals"
            )
        for name, ps in (run.data.get("per_sample") or {}).items():
            keys = {"sample_id", "valid", "l2", "agent_collision", "curb_collision"}
            _check(path, keys <= set(ps), f"per_sample of {name} without {sorted(keys - set(ps))}")
    return run


def run_from_file(path: str | os.PathLike) -> Run | None:
    """The run a file holds, or ``None`` when it is none of the known outputs.

    Raises:
        SourceReadError: the file is unreadable or a JSON file is malformed.
    """
    path = Path(path)
    if path.suffix == ".parquet":
        summary = path.with_name(path.name + ".summary.json")
        if not summary.is_file():
            raise SourceReadError(path, f"no annotation summary {summary.name} beside it")
        return run_from_file(summary)
    if path.suffix != ".json":
        return None
    data = _read_json(path)
    if not isinstance(data, dict):
        return None
    if data.get("format") == ANNOTATION_FORMAT:
        return AnnotationRun(path.with_name(path.name.removesuffix(".summary.json")), data)
    if "scenarios" in data and "aggregate" in data:
        return _validate(path, ClosedLoopRun(path, data, _animations(path, data)))
    if "table" in data and "rows" in data:
        figures = tuple(sorted((path.parent / "figures").glob(f"{data['table']}_*.png")))
        return _validate(path, ExperimentRun(path, data, figures))
    if "protocols" in data and "num_samples" in data:
        return _validate(path, OpenLoopRun(path, data))
    return None


def find_runs(paths: list[str | os.PathLike]) -> list[Run]:
    """The runs in ``paths`` (files, or folders searched one level deep), in the order given.

    Raises:
        InputError: a path that does not exist, or that holds no known output.
        SourceReadError: an output file that cannot be read.
    """
    runs: list[Run] = []
    for given in paths:
        p = Path(given)
        if p.is_file():
            run = run_from_file(p)
            if run is None:
                raise InputError(
                    f"{p}: not an output of experiment, eval, closedloop or annotate (unknown content)"
                )
            runs.append(run)
        elif p.is_dir():
            found = []
            for f in sorted(p.iterdir()):
                if f.is_file() and (f.suffix == ".json" or f.name.endswith(".summary.json")):
                    run = run_from_file(f)
                    if run is not None:
                        found.append(run)
            if not found:
                raise InputError(
                    f"{p}: no output of experiment, eval, closedloop or annotate in it "
                    "(closedloop.json, table*.json, an eval -o JSON or a .summary.json)"
                )
            runs += found
        else:
            raise InputError(f"{p}: no such file or folder")
    return runs


__all__ = [
    "AnnotationRun",
    "ClosedLoopRun",
    "ExperimentRun",
    "OpenLoopRun",
    "Run",
    "find_runs",
    "run_from_file",
]
