"""The README's quick start runs as written, and so does the demo it names."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from cordriver.cli.main import main

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_two_setup_commands_and_demo():
    text = README.read_text()
    setup = text.split("## Set up", 1)[1].split("##", 1)[0]
    commands = re.findall(r"```bash\n(.*?)```", setup, flags=re.S)
    assert commands[0].split("\n")[:2] == ['pip install -e ".[dev]"', "pytest -q"]
    assert "cordriver demo" in commands[1]


def test_readme_python_blocks_run(capsys):
    blocks = python_blocks()
    assert blocks, "README has no python block"
    for block in blocks:
        exec(compile(block, str(README), "exec"), {"__name__": "__readme__"})
    assert capsys.readouterr().out.strip()


def test_demo_runs(tmp_path, capsys):
    args = ["demo", "-o", str(tmp_path / "demo"), "--method-epochs", "2", "--method-scenes", "4"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "demo finished" in out
    assert "[6/6]" in out and "CorDriver+ (qp-refined)" in out
    for figure in ("scene.png", "corridor.png", "method_corridors.png", "method_metrics.png"):
        assert (tmp_path / "demo" / figure).stat().st_size > 10_000
    assert "[5/5]" in out and "solved" in out
    # No optimized trajectory drives backwards: no keyframe step reverses the previous one's direction.
    from cordriver.metrics.predictions import load_predictions

    for sid, p in load_predictions(tmp_path / "demo" / "predictions.json").items():
        xy = np.vstack([np.zeros((1, 2)), np.asarray(p["trajectory"])])
        seg = np.diff(xy, axis=0)
        moving = np.linalg.norm(seg, axis=1) > 0.05
        for a, b in zip(seg[:-1][moving[:-1] & moving[1:]], seg[1:][moving[:-1] & moving[1:]], strict=True):
            assert a @ b > -0.5 * np.linalg.norm(a) * np.linalg.norm(b), sid
    # The predictions it writes are read back by the eval command.
    assert (
        main(
            [
                "eval",
                str(tmp_path / "demo" / "predictions.json"),
                "--data",
                "synthetic:4:0",
                "--protocol",
                "exact",
            ]
        )
        == 0
    )
    assert "exact" in capsys.readouterr().out
