"""The foundation's commands on the real scenes."""

from __future__ import annotations

import pickle

import pytest

from cordriver.cli.main import main


def test_info_real_scenes(nuscenes_mini_dir, capsys):
    assert main(["info", str(nuscenes_mini_dir)]) == 0
    out = capsys.readouterr().out
    lines = out.strip().splitlines()
    assert len(lines) == 2 + 8 + 1
    assert "scene-0655" in out and "swapped: fixed" in out
    total = lines[-1].split()
    assert total[:2] == ["total", "(8)"]
    # keyframes and planning keyframes
    assert "323" in total and "275" in total


def test_info_bad_file_is_reported(tmp_path, capsys):
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(pickle.dumps([1]))
    assert main(["info", str(bad)]) == 1
    captured = capsys.readouterr()
    assert "bad.pkl" in captured.out and "UNREADABLE: expected a scenario dict" in captured.out
    assert "bad.pkl: expected a scenario dict" in captured.err


def test_viz_scene(nuscenes_mini_dir, tmp_path):
    path = sorted(nuscenes_mini_dir.glob("*0655*.pkl"))[0]
    out = tmp_path / "bev.png"
    assert main(["viz", "scene", str(path), "--keyframe", "10", "-o", str(out)]) == 0
    assert out.stat().st_size > 10_000


def test_viz_scene_bad_keyframe(nuscenes_mini_dir, tmp_path, capsys):
    path = sorted(nuscenes_mini_dir.glob("*0655*.pkl"))[0]
    assert main(["viz", "scene", str(path), "--keyframe", "500", "-o", str(tmp_path / "x.png")]) == 1
    assert "out of range" in capsys.readouterr().err


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_version(capsys):
    with pytest.raises(SystemExit):
        main(["--version"])
    assert "cordriver" in capsys.readouterr().out
