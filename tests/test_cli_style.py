"""One command-line style (issue 24, docs/cli.md): --data, -o/--output, --threads with one
default, --overwrite where a command writes, defaults in --help, plain-text help, no prefix
matching, -v after the command."""

from __future__ import annotations

import re

import pytest

from cordriver.cli._common import THREADS_DEFAULT
from cordriver.cli.main import build_parser, main

COMMANDS = [
    "demo",
    "info",
    "viz scene",
    "viz corridor",
    "viz closedloop",
    "annotate",
    "export vad",
    "compare",
    "eval",
    "features build",
    "features info",
    "train",
    "predict",
    "closedloop",
    "experiment",
]
WRITERS = {c for c in COMMANDS if c not in ("info", "features info")}
READS_DATA = {
    "info",
    "viz scene",
    "viz corridor",
    "viz closedloop",
    "annotate",
    "eval",
    "features build",
    "train",
    "predict",
    "closedloop",
    "experiment",
}


def _help(command: str, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main([*command.split(), "--help"])
    assert exc.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("command", COMMANDS)
def test_help_is_plain_text_with_the_shared_options(command, capsys):
    text = _help(command, capsys)
    assert "``" not in text and not re.search(r":(func|class|mod|meth|attr):`", text), text
    assert "--threads" in text and "-v, --verbose" in text
    if command in WRITERS:
        assert "-o " in text and "--output" in text and "--overwrite" in text
    if command in READS_DATA:
        assert "--data" in text


def test_defaults_are_shown(capsys):
    text = _help("eval", capsys)
    assert "(default: 1000)" in text  # --bootstrap, whose help did not state it
    text = _help("closedloop", capsys)
    assert re.search(r"--threads THREADS\s+torch CPU threads[^-]*\(default:\s+1\)", text)
    assert "(default: lqr)" in text


def test_one_threads_default_everywhere():
    parser = build_parser()
    for command in COMMANDS:
        argv = command.split()
        extra = {
            "viz corridor": ["a.parquet"],
            "export vad": ["--infos", "i.pkl", "--annotations", "a.parquet", "-o", "o.pkl"],
            "compare": ["a", "b"],
            "features build": ["-o", "d"],
            "features info": ["d"],
            "train": ["-o", "d"],
            "predict": ["m.ckpt", "-o", "p.json"],
            "annotate": ["-o", "a.parquet"],
            "experiment": ["table1"],
        }.get(command, [])
        args = parser.parse_args([*argv, *extra])
        assert args.threads == THREADS_DEFAULT == 1, command


def test_no_prefix_matching_and_data_everywhere():
    parser = build_parser()
    args = parser.parse_args(["annotate", "--data", "synthetic:1", "-o", "a.parquet"])
    assert args.data == ["synthetic:1"] and args.dataroot is None  # not taken as --dataroot
    with pytest.raises(SystemExit):
        parser.parse_args(["annotate", "--datar", "x", "-o", "a.parquet"])
    with pytest.raises(SystemExit):
        parser.parse_args(["eval", "--boot", "10", "--baseline", "logged", "--data", "x"])
    # the old positionals stay as aliases
    assert parser.parse_args(["info", "x.pkl"]).inputs == ["x.pkl"]
    assert parser.parse_args(["info", "--data", "x.pkl"]).data == ["x.pkl"]
    assert parser.parse_args(["viz", "scene", "--data", "x.pkl"]).data == "x.pkl"
    assert parser.parse_args(["viz", "corridor", "a.parquet", "--input", "x.pkl"]).data == "x.pkl"
    # -o / --output everywhere; the old spellings stay as aliases
    assert parser.parse_args(["demo", "--output-dir", "d"]).output == "d"
    assert parser.parse_args(["experiment", "table1", "--output-dir", "d"]).output == "d"
    assert parser.parse_args(["compare", "a", "b", "--json", "s.json"]).output == "s.json"
    assert parser.parse_args(["train", "-o", "d", "--build-workers", "3"]).workers == 3
    assert parser.parse_args(["closedloop", "-j", "2"]).workers == 2


def test_verbose_after_the_command():
    parser = build_parser()
    assert parser.parse_args(["info", "x", "-v"]).verbose is True
    assert parser.parse_args(["-v", "info", "x"]).verbose is True
    assert parser.parse_args(["info", "x"]).verbose is False


def test_info_takes_data(capsys):
    assert main(["info", "--data", "synthetic:1"]) == 0
    assert "synthetic-00000" in capsys.readouterr().out


def test_annotate_then_viz_corridor_on_synthetic_data(tmp_path, capsys):
    """The README's sequence on generated scenes: the annotation records scene:synthetic-NNNNN,
    which viz corridor generates again (no --data needed)."""
    ann = tmp_path / "ann.parquet"
    assert main(["annotate", "--data", "synthetic:1:3", "-o", str(ann), "-q"]) == 0
    png = tmp_path / "c.png"
    assert main(["viz", "corridor", str(ann), "--keyframe", "2", "-o", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert "differs" not in capsys.readouterr().err  # the regenerated scene is the annotated one
