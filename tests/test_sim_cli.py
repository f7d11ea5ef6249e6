"""``cordriver closedloop`` and ``cordriver viz closedloop`` end to end on small synthetic scenes."""

from __future__ import annotations

import json

from cordriver.cli.main import main


def test_closedloop_writes_table_json_and_animation(tmp_path, capsys):
    out = tmp_path / "report"
    code = main(
        [
            "closedloop",
            "--data",
            "synthetic:2",
            "--planner",
            "idm",
            "--agents",
            "idm",
            "log",
            "--max-duration",
            "3",
            "--stride",
            "10",
            "--bootstrap",
            "50",
            "-o",
            str(out),
        ]
    )
    assert code == 0
    text = (out / "closedloop.txt").read_text()
    assert "CLS-R" in text and "CLS-NR" in text and "PDMS" in text and "synthetic-00000" in text
    report = json.loads((out / "closedloop.json").read_text())
    assert set(report["aggregate"]) == {"CLS-NR", "CLS-R", "PDMS", "DS-NR", "DS-R"}
    assert "SR-NR" in text and "SR-R" in text and "x real time end to end" in text
    assert set(report["aggregate"]["DS-NR"]) == {"score", "route_completion", "infraction_penalty", "success"}
    assert len(report["scenarios"]) == 4 and report["pdms_samples"]
    assert all(0.0 <= s["driving"]["score"] <= 1.0 for s in report["scenarios"])
    assert 0.0 <= report["aggregate"]["CLS-R"]["score"]["mean"] <= 1.0
    gifs = list((out / "animations").glob("*.gif"))
    assert len(gifs) == 2 and all(g.stat().st_size > 0 for g in gifs)
    assert "CLS-R" in capsys.readouterr().out


def test_closedloop_skips_unreadable_inputs(tmp_path, capsys):
    bad = tmp_path / "broken.pkl"
    bad.write_bytes(b"not a pickle")
    out = tmp_path / "report"
    code = main(
        [
            "closedloop",
            "--data",
            str(bad),
            "synthetic:1",
            "--max-duration",
            "1",
            "--no-pdms",
            "--animate",
            "0",
            "-o",
            str(out),
        ]
    )
    assert code == 0
    report = json.loads((out / "closedloop.json").read_text())
    assert [s["input"] for s in report["skipped_inputs"]] == [str(bad)]
    assert "skipped" in capsys.readouterr().err
    assert main(["closedloop", "--data", str(bad), "synthetic:1", "--strict", "-o", str(out)]) != 0


def test_closedloop_refuses_unknown_planners(tmp_path):
    assert main(["closedloop", "--data", "synthetic:1", "--planner", "nonsense", "-o", str(tmp_path)]) == 2
    ckpt = tmp_path / "model.ckpt"
    ckpt.write_bytes(b"")
    assert (
        main(
            [
                "closedloop",
                "--data",
                "synthetic:1",
                "--planner",
                str(ckpt),
                "--mode",
                "qp",
                "-o",
                str(tmp_path),
            ]
        )
        == 1  # an unreadable checkpoint is bad input (docs/cli.md), an unknown name a usage error
    )


def test_closedloop_runs_a_checkpoint(tmp_path):
    import pytorch_lightning as pl
    import torch

    from cordriver.model.config import FEATURES_TINY, PLANNER_TINY, TRAIN_M2
    from cordriver.training.stage1 import Stage1Module

    module = Stage1Module.create(TRAIN_M2, PLANNER_TINY, FEATURES_TINY)
    ckpt = tmp_path / "tiny.ckpt"
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": dict(module.hparams),
            "pytorch-lightning_version": pl.__version__,
        },
        ckpt,
    )
    out = tmp_path / "report"
    args = [
        "closedloop",
        "--data",
        "synthetic:1",
        "--planner",
        str(ckpt),
        "--max-duration",
        "1",
        "--animate",
        "0",
        "--no-pdms",
    ]
    assert main(args + ["--mode", "qp", "--tracker", "plan-controls", "-o", str(out)]) == 0
    report = json.loads((out / "closedloop.json").read_text())
    assert report["scenarios"][0]["nuplan"]["score"] >= 0.0
    assert (
        main(args + ["--mode", "qp-refined", "--tracker", "plan-controls", "-o", str(out), "--overwrite"])
        == 0
    )
    report = json.loads((out / "closedloop.json").read_text())
    assert report["scenarios"][0]["nuplan"]["score"] >= 0.0


def test_viz_closedloop(tmp_path):
    path = tmp_path / "anim.gif"
    assert (
        main(
            [
                "viz",
                "closedloop",
                "synthetic:1",
                "--planner",
                "idm",
                "--max-duration",
                "1",
                "--stride",
                "5",
                "-o",
                str(path),
            ]
        )
        == 0
    )
    assert path.stat().st_size > 0


def test_closedloop_resume_simulates_only_the_unfinished_shards(tmp_path):
    out = tmp_path / "report"
    argv = [
        "closedloop",
        "--data",
        "synthetic:3",
        "--planner",
        "constant-velocity",
        "--max-duration",
        "2",
        "--no-pdms",
        "--animate",
        "0",
        "--bootstrap",
        "20",
        "--scenes-per-shard",
        "1",
        "-o",
        str(out),
    ]
    assert main(argv) == 0
    first = json.loads((out / "closedloop.json").read_text())
    manifests = sorted((out / "parts").glob("*.manifest.json"))
    assert len(manifests) == 3 and len(list((out / "parts").glob("*.scenarios.parquet"))) == 3
    manifests[1].unlink()  # a shard that was in flight when the job was killed
    assert main([*argv, "--resume"]) == 0
    resumed = json.loads((out / "closedloop.json").read_text())
    assert resumed["resumed_scenes"] == 2
    assert resumed["scenarios"] == first["scenarios"] and resumed["aggregate"] == first["aggregate"]
    assert main(argv) == 1  # the report exists: refused without --resume / --overwrite
    assert main([*argv, "--overwrite"]) == 0  # everything runs again
    assert json.loads((out / "closedloop.json").read_text())["resumed_scenes"] == 0


def test_closedloop_reads_scenes_only_in_its_workers(tmp_path, monkeypatch):
    """With 2 workers the command itself loads no scene, but the one it animates."""
    import os

    from cordriver.sources import SyntheticSeed

    driver, loads, load = os.getpid(), [], SyntheticSeed.load

    def counted(self):
        if os.getpid() == driver:
            loads.append(self.key)
        return load(self)

    monkeypatch.setattr(SyntheticSeed, "load", counted)
    argv = ["closedloop", "--data", "synthetic:3", "--max-duration", "1", "--no-pdms", "--workers", "2"]
    argv += ["--scenes-per-shard", "1", "--bootstrap", "10", "--stride", "10"]
    assert main([*argv, "--animate", "0", "-o", str(tmp_path / "a")]) == 0
    assert loads == [] and len(json.loads((tmp_path / "a" / "closedloop.json").read_text())["scenarios"]) == 3
    assert main([*argv, "--animate", "1", "-o", str(tmp_path / "b")]) == 0
    assert loads == ["scene:synthetic-00000"]


THREADS_SCRIPT = """
import torch
torch.set_num_threads(1)
from cordriver.model.config import FEATURES_TINY, PLANNER_TINY, TRAIN_M2
from cordriver.sim import SceneWorld, SimConfig, simulate
from cordriver.sim.learned import LearnedPlanner
from cordriver.sources.synthetic import generate_scenes
from cordriver.training.stage1 import Stage1Module
module = Stage1Module.create(TRAIN_M2, PLANNER_TINY, FEATURES_TINY)
planner = LearnedPlanner(module.model, module.feature_config, "qp")
seen, model = [], planner.model.forward
planner.model.forward = lambda batch: (seen.append(torch.get_num_threads()), model(batch))[1]
worlds = [SceneWorld(s) for s in generate_scenes(8, seed=5)]
simulate(worlds, planner, SimConfig(agents="log", tracker="plan-controls", max_duration_s=2.0))
print(sorted(set(seen)), len(seen), torch.get_num_threads())
"""


def test_the_learned_planner_keeps_torch_on_the_threads_it_was_given():
    """In a fresh process (numba's threading layer starts in the first QP step and sets the
    OpenMP thread count, torch's included, to every core): with torch on 1 thread, every model
    call of a qp-mode rollout and the process after it still have 1 thread."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    env.pop("OMP_NUM_THREADS", None)
    env["NUMBA_NUM_THREADS"] = str(max(2, os.cpu_count() or 2))
    run = subprocess.run([sys.executable, "-c", THREADS_SCRIPT], env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    seen, calls, after = run.stdout.strip().splitlines()[-1].rsplit(" ", 2)
    assert seen == "[1]" and int(calls) >= 4 and after == "1"
