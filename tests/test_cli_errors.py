"""Every command, given bad arguments on purpose, fails with one line naming the file and the
reason and a documented exit status (docs/cli.md), never with a traceback (issue 24)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest
import torch

from cordriver.cli.main import main

FILE_KEYS = (
    "empty",
    "random",
    "state_dict",
    "scene",
    "not_pickle",
    "not_json",
    "results",
    "other_preds",
    "existing",
    "parquet",
    "missing",
)


@pytest.fixture
def files(tmp_path):
    """Bad inputs of every kind, and an existing plain file to use as a folder output."""
    f = {
        "empty": tmp_path / "empty.ckpt",
        "random": tmp_path / "random.ckpt",
        "state_dict": tmp_path / "state_dict.ckpt",
        "scene": tmp_path / "X.pkl",
        "not_pickle": tmp_path / "bad.pkl",
        "not_json": tmp_path / "bad.json",
        "results": tmp_path / "results.json",
        "other_preds": tmp_path / "other.json",
        "existing": tmp_path / "existing.txt",
        "parquet": tmp_path / "bad.parquet",
    }
    f["empty"].write_bytes(b"")
    f["random"].write_bytes(bytes(range(256)) * 8)
    torch.save({"weight": torch.zeros(3)}, f["state_dict"])
    f["scene"].write_bytes(pickle.dumps({"id": "x", "not": "a scenario"}))
    f["not_pickle"].write_bytes(b"\x00garbage")
    f["not_json"].write_text("{not json")
    f["results"].write_text(json.dumps({"predictions": "P.json", "protocols": {}}))
    f["other_preds"].write_text(json.dumps({"elsewhere-00001/0": {"trajectory": [[0.0, 0.0]] * 6}}))
    f["existing"].write_text("keep me")
    f["parquet"].write_bytes(b"PAR1 not really")
    f["missing"] = tmp_path / "missing.pkl"
    f["tmp"] = tmp_path
    return f


def _cases(f) -> dict:
    """Name -> (argv, the text the error line must name)."""
    t = f["tmp"]
    return {
        "predict empty checkpoint": (
            ["predict", f["empty"], "--data", "synthetic:1", "-o", t / "p.json"],
            "empty.ckpt",
        ),
        "predict random checkpoint": (
            ["predict", f["random"], "--data", "synthetic:1", "-o", t / "p.json"],
            "random.ckpt",
        ),
        "predict state-dict checkpoint": (
            ["predict", f["state_dict"], "--data", "synthetic:1", "-o", t / "p.json"],
            "state_dict.ckpt",
        ),
        "predict missing checkpoint": (
            ["predict", f["missing"], "--data", "synthetic:1", "-o", t / "p.json"],
            "missing.pkl",
        ),
        "predict -o an input": (
            ["predict", f["empty"], "--data", "synthetic:1", "-o", f["empty"]],
            "empty.ckpt",
        ),
        "predict -o an existing file": (
            ["predict", f["empty"], "--data", "synthetic:1", "-o", f["existing"]],
            "existing.txt",
        ),
        "viz scene X.pkl -o X.pkl": (["viz", "scene", f["scene"], "-o", f["scene"]], "X.pkl"),
        "viz scene unreadable": (["viz", "scene", f["not_pickle"], "-o", t / "s.png"], "bad.pkl"),
        "viz scene no input": (["viz", "scene", "-o", t / "s.png"], "--data"),
        "viz corridor bad file": (["viz", "corridor", f["parquet"], "-o", t / "c.png"], "bad.parquet"),
        "viz closedloop bad planner": (
            ["viz", "closedloop", "synthetic:1", "--planner", "nonsense", "-o", t / "a.gif"],
            "nonsense",
        ),
        "eval not json": (["eval", f["not_json"], "--data", "synthetic:1", "--bootstrap", "0"], "bad.json"),
        "eval results as predictions": (
            ["eval", f["results"], "--data", "synthetic:1", "--bootstrap", "0"],
            "results.json",
        ),
        "eval predictions of other data": (
            ["eval", f["other_preds"], "--data", "synthetic:1", "--bootstrap", "0"],
            "elsewhere-00001/0",
        ),
        "eval -o an input": (
            ["eval", f["other_preds"], "--data", "synthetic:1", "-o", f["other_preds"]],
            "other.json",
        ),
        "compare bad files": (["compare", f["not_pickle"], f["parquet"]], "bad.pkl"),
        "compare --json an input": (
            ["compare", f["parquet"], f["not_pickle"], "--json", f["parquet"]],
            "bad.parquet",
        ),
        "annotate X.pkl -o X.pkl": (["annotate", f["scene"], "-o", f["scene"]], "X.pkl"),
        "annotate -o an existing file": (["annotate", "synthetic:1", "-o", f["existing"]], "existing.txt"),
        "annotate bad config": (
            ["annotate", "synthetic:1", "-o", t / "a.parquet", "--config", f["not_json"]],
            "bad.json",
        ),
        "export vad bad infos": (
            ["export", "vad", "--infos", f["not_pickle"], "--annotations", f["parquet"], "-o", t / "o.pkl"],
            "bad.pkl",
        ),
        "features build -o an existing file": (
            ["features", "build", "--data", "synthetic:1", "-o", f["existing"]],
            "existing.txt",
        ),
        "features info missing": (["features", "info", t / "nocache"], "nocache"),
        "closedloop -o an existing file": (
            ["closedloop", "--data", "synthetic:1", "-o", f["existing"]],
            "existing.txt",
        ),
        "closedloop bad checkpoint": (
            ["closedloop", "--data", "synthetic:1", "--planner", str(f["random"]), "-o", t / "cl"],
            "random.ckpt",
        ),
        "train -o an existing file": (
            ["train", "--data", "synthetic:1", "-o", f["existing"]],
            "existing.txt",
        ),
        "train bad --config": (
            ["train", "--data", "synthetic:1", "-o", t / "run", "--config", "{oops"],
            "config",
        ),
        "experiment -o an existing file": (
            ["experiment", "table1", "--quick", "-o", f["existing"]],
            "existing.txt",
        ),
        "experiment bad --stage1-checkpoint": (
            [
                "experiment",
                "table1",
                "--quick",
                "--data",
                "synthetic:3",
                "-o",
                t / "rep",
                "--stage1-checkpoint",
                "M2",
            ],
            "PRESET=PATH",
        ),
        "demo -o an existing file": (["demo", "-o", f["existing"]], "existing.txt"),
        "demo no scenes": (["demo", "--scenes", "0", "-o", t / "demo"], "--scenes"),
        "info unreadable": (["info", f["not_pickle"]], "bad.pkl"),
    }


CASE_NAMES = list(_cases(dict.fromkeys(FILE_KEYS, Path("x")) | {"tmp": Path("t")}))


@pytest.mark.parametrize("name", CASE_NAMES)
def test_bad_arguments_give_one_line_not_a_traceback(name, files, capsys):
    argv, named = _cases(files)[name]
    before = files["existing"].read_text()
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err, err
    assert "unexpected" not in err, err
    assert rc in (1, 2, 3), (rc, err)
    lines = [line for line in err.splitlines() if line.startswith("error") or ": error:" in line]
    assert lines, err
    assert any(named in line for line in lines), (named, lines)
    assert files["existing"].read_text() == before


def test_verbose_shows_the_traceback(files, capsys):
    """-v (before or after the command) adds the traceback of the same failure."""
    argv = ["predict", str(files["random"]), "--data", "synthetic:1", "-o", str(files["tmp"] / "p.json")]
    for flags in (["-v", *argv], [*argv, "-v"]):
        assert main(flags) == 1
        assert "Traceback" in capsys.readouterr().err


def test_unexpected_errors_are_one_line_with_a_hint(monkeypatch, capsys):
    """A bug (an exception that is no CordriverError) is one line that says so, exit status 1."""

    def boom(args):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr("cordriver.cli.main.build_parser", lambda: _parser_with(boom))
    assert main(["info", "x"]) == 1
    err = capsys.readouterr().err
    assert "unexpected ZeroDivisionError: a bug" in err and "Traceback" not in err
    assert main(["-v", "info", "x"]) == 1
    assert "Traceback" in capsys.readouterr().err


def _parser_with(func):
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers()
    s = sub.add_parser("info")
    s.add_argument("x")
    s.set_defaults(func=func)
    return p


def test_interrupt_exits_130(monkeypatch, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr("cordriver.cli.main.build_parser", lambda: _parser_with(interrupted))
    assert main(["info", "x"]) == 130
    assert "interrupted" in capsys.readouterr().err
