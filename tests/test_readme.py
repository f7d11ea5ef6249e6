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
    assert commands[0].split("\n")[:2] == ['pip install -e ".[dev]"', "pytest -q -n 2"]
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


def main_job_commands() -> list[list[str]]:
    """The README's "main job" block, one argument list per line (comments dropped)."""
    import shlex

    section = README.read_text().split("## The main job on your logs", 1)[1].split("\n## ", 1)[0]
    block = re.findall(r"```bash\n(.*?)```", section, flags=re.S)[0]
    lines = [line.split("  #", 1)[0].strip() for line in block.strip().splitlines()]
    return [shlex.split(line)[1:] for line in lines if line]


def test_readme_main_job_runs_as_written(tmp_path, capsys, monkeypatch):
    """Each line of the main-job block runs in order, on tiny data: the real folders become one
    scene of them, synthetic:200 / synthetic:20 become 2 scenes, training 1 epoch of 1 batch and
    the closed loop 2 s per scene; every flag and every path between the steps is as written."""
    from conftest import require_data_dir

    nuscenes = sorted(require_data_dir("nuscenes-mini-scenarionet").glob("*.pkl"))[0]
    waymo = sorted(require_data_dir("waymo-scenarionet-more").glob("*.pkl"))[0]
    av2 = sorted(p for p in (require_data_dir("argoverse2") / "motion-forecasting").iterdir() if p.is_dir())[
        0
    ]
    ngsim = sorted(require_data_dir("commonroad-ngsim").glob("*.xml"))[0]
    tiny = {
        "../shared/data/nuscenes-mini-scenarionet": str(nuscenes),
        "../shared/data/waymo-scenarionet-more": str(waymo),
        "../shared/data/argoverse2": str(av2),
        "../shared/data/commonroad-ngsim": str(ngsim),
        "synthetic:200": "synthetic:2",
        "synthetic:20:1000": "synthetic:2:1000",
    }
    monkeypatch.chdir(tmp_path)
    commands = main_job_commands()
    assert [c[0] for c in commands] == [
        "info",
        "annotate",
        "train",
        "predict",
        "eval",
        "closedloop",
        "report",
    ]
    for argv in commands:
        argv = [tiny.get(a, a) for a in argv]
        if argv[0] == "train":
            argv += [
                "--max-epochs",
                "1",
                "--limit-train-batches",
                "1",
                "--size",
                "tiny",
                "--features",
                "tiny",
            ]
        if argv[0] == "closedloop":
            argv += ["--max-duration", "2", "--animate", "0"]
        assert main(argv) == 0, argv
        capsys.readouterr()
    assert (tmp_path / "report.html").stat().st_size > 10_000
