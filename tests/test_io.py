"""Atomic file writes and the pickle reader."""

from __future__ import annotations

import pytest

from cordriver._io import atomic_path, atomic_write_bytes, atomic_write_text, read_pickle
from cordriver.errors import SourceReadError


def leftovers(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def test_atomic_write_replaces_and_leaves_nothing_behind(tmp_path):
    target = tmp_path / "out.json"
    atomic_write_text(target, "old")
    assert atomic_write_text(target, "new ü") == target
    assert target.read_text(encoding="utf-8") == "new ü"
    atomic_write_bytes(target, b"\x00\x01")
    assert target.read_bytes() == b"\x00\x01"
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_failed_write_keeps_the_old_file(tmp_path, error):
    target = tmp_path / "table.parquet"
    target.write_text("old")
    with pytest.raises(error):
        with atomic_path(target) as tmp:
            assert tmp.parent == tmp_path and tmp.name.startswith(".table.parquet.")
            tmp.write_text("half")
            raise error
    assert target.read_text() == "old"
    assert leftovers(tmp_path) == []


def test_failed_write_without_a_previous_file(tmp_path):
    target = tmp_path / "new.txt"
    with pytest.raises(ValueError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise ValueError("writer failed")
    assert not target.exists() and leftovers(tmp_path) == []


def test_temporary_names_differ(tmp_path):
    with atomic_path(tmp_path / "a") as t1, atomic_path(tmp_path / "a") as t2:
        assert t1 != t2
        t1.write_text("1")
        t2.write_text("2")
    assert (tmp_path / "a").read_text() == "1"  # the outer block ends last and wins
    assert leftovers(tmp_path) == []


def test_read_pickle_errors(tmp_path):
    with pytest.raises(SourceReadError, match="file not found"):
        read_pickle(tmp_path / "none.pkl")
    with pytest.raises(SourceReadError, match="cannot be read .IsADirectoryError"):
        read_pickle(tmp_path)
    (tmp_path / "t.pkl").write_text("text")
    with pytest.raises(SourceReadError, match="not a readable pickle"):
        read_pickle(tmp_path / "t.pkl")
