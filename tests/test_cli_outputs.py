"""The output policy (cordriver.cli._output, docs/cli.md) in every command that writes.

Each command is run with an output that is one of its inputs, an output that exists, an
output whose parent folders do not exist, and an output in a folder that cannot be written.
The inputs are dummy files: the policy runs before any input is read, so a refusal must name
the output, leave every file as it was and cost no work.

Read-only folders: the tests run as root in CI, where ``chmod`` does not stop a write. Two
cases stand in for it: (a) a folder with mode 0o555, where as root ``os.access`` is replaced
by the permission-bit answer a normal user gets (the policy asks ``os.access`` first); and
(b) an output under a plain file, which no user, root included, can create.
"""

from __future__ import annotations

import os
import stat

import pytest

from cordriver.cli.main import main

# name -> argv(input, output); the input is any file or folder the command reads
FILE_COMMANDS = {
    "predict": lambda i, o: ["predict", i, "--data", "synthetic:1", "-o", o],
    "eval": lambda i, o: ["eval", i, "--data", "synthetic:1", "--bootstrap", "0", "-o", o],
    "compare": lambda i, o: ["compare", i, i, "--json", o],
    "annotate": lambda i, o: ["annotate", i, "-o", o],
    "export vad": lambda i, o: ["export", "vad", "--infos", i, "--annotations", i, "-o", o],
    "viz scene": lambda i, o: ["viz", "scene", i, "-o", o],
    "viz corridor": lambda i, o: ["viz", "corridor", i, "-o", o],
    "viz closedloop": lambda i, o: ["viz", "closedloop", i, "-o", o],
}
# name -> (argv(input, output), an entry the command writes in its folder)
FOLDER_COMMANDS = {
    "train": (lambda i, o: ["train", "--data", i, "-o", o], "train.json"),
    "features build": (lambda i, o: ["features", "build", "--data", i, "-o", o], "manifest.json"),
    "closedloop": (lambda i, o: ["closedloop", "--data", i, "-o", o], "closedloop.json"),
    "experiment": (lambda i, o: ["experiment", "table1", "--data", i, "-o", o], "table1.md"),
    "demo": (lambda i, o: ["demo", "-o", o], "predictions.json"),
}
ALL = list(FILE_COMMANDS) + list(FOLDER_COMMANDS)


def _argv(name, inp, out):
    make = FILE_COMMANDS.get(name) or FOLDER_COMMANDS[name][0]
    return [str(a) for a in make(inp, out)]


def _run(argv, capsys):
    rc = main(argv)
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err and "unexpected" not in err, err
    return rc, [line for line in err.splitlines() if line.startswith("error")]


def _snapshot(root):
    return {p: (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


@pytest.fixture
def dummy(tmp_path):
    p = tmp_path / "input.pkl"
    p.write_bytes(b"an input that must survive")
    return p


@pytest.mark.parametrize("name", list(FILE_COMMANDS))
def test_file_output_that_is_an_input_is_refused(name, dummy, capsys):
    before = _snapshot(dummy.parent)
    rc, errors = _run(_argv(name, dummy, dummy), capsys)
    assert rc == 1 and len(errors) == 1
    assert f"{dummy}: is the input {dummy}" in errors[0]
    assert "--overwrite" not in errors[0]  # never recommend replacing an input
    assert _snapshot(dummy.parent) == before


def test_a_link_to_an_input_is_the_input(dummy, tmp_path, capsys):
    """os.path.samefile: a hard link or a symbolic link to the input is refused too."""
    hard, soft = tmp_path / "hard.pkl", tmp_path / "soft.pkl"
    os.link(dummy, hard)
    soft.symlink_to(dummy)
    for link in (hard, soft):
        rc, errors = _run(_argv("viz scene", dummy, link), capsys)
        assert rc == 1 and "is the input" in errors[0]
    assert dummy.read_bytes() == b"an input that must survive"


@pytest.mark.parametrize("name", [n for n in FOLDER_COMMANDS if n != "demo"])  # demo reads no input
@pytest.mark.parametrize("where", ["the folder", "inside an entry"])
def test_folder_output_holding_an_input_is_refused(name, where, tmp_path, capsys):
    folder = tmp_path / "out"
    entry = FOLDER_COMMANDS[name][1]
    if where == "the folder":
        folder.mkdir()
        inp = folder
    else:  # an input where the command writes (e.g. --data run/train.json -o run)
        inp = folder / entry
        inp.parent.mkdir(parents=True)
        inp.write_bytes(b"input")
    before = _snapshot(tmp_path)
    rc, errors = _run(_argv(name, inp, folder), capsys)
    assert rc == 1 and len(errors) == 1 and str(folder) in errors[0]
    assert "the input" in errors[0] and "--overwrite" not in errors[0]
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("name", ALL)
def test_existing_output_needs_overwrite(name, dummy, tmp_path, capsys):
    if name in FILE_COMMANDS:
        out = tmp_path / "out.json"
        out.write_bytes(b"old")
    else:
        out = tmp_path / "out"
        out.mkdir()
        (out / FOLDER_COMMANDS[name][1]).write_bytes(b"old")
    before = _snapshot(tmp_path)
    rc, errors = _run(_argv(name, dummy, out), capsys)
    assert rc == 1 and len(errors) == 1 and str(out) in errors[0]
    if name == "features build":  # a folder that is no cache is never emptied, --overwrite or not
        (out / "manifest.json").unlink()
        (out / "notes.txt").write_bytes(b"old")
        before = _snapshot(tmp_path)
        rc, errors = _run([*_argv(name, dummy, out), "--overwrite"], capsys)
        assert rc == 1 and "not a feature cache" in errors[0]
    else:
        assert "--overwrite" in errors[0]
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("name", [n for n in ALL if n != "demo"])  # demo has no input to fail on
def test_missing_parent_folders_are_created_before_the_work(name, tmp_path, capsys):
    """The output's parents exist when the work starts; here the work then fails on the input
    (a missing file), so the error names the input, not the output."""
    missing = tmp_path / "missing.pkl"
    out = tmp_path / "new" / "deeper" / ("out.json" if name in FILE_COMMANDS else "out")
    rc, errors = _run(_argv(name, missing, out), capsys)
    assert rc != 0
    assert (tmp_path / "new" / "deeper").is_dir()
    assert all(str(out) + ":" not in e for e in errors), errors


def test_missing_parent_folders_real_writes(tmp_path, capsys):
    """Two commands that are cheap to finish write into folders that did not exist."""
    out = tmp_path / "a" / "b" / "r.json"
    argv = [
        "eval",
        "--baseline",
        "logged",
        "--data",
        "synthetic:1",
        "--protocol",
        "exact",
        "--bootstrap",
        "0",
    ]
    assert main([*argv, "-o", str(out), "-q"]) == 0 and out.stat().st_size > 100
    png = tmp_path / "c" / "d" / "s.png"
    assert main(["viz", "scene", "synthetic:1", "-o", str(png)]) == 0 and png.stat().st_size > 1000
    assert not list(tmp_path.rglob("*.tmp"))  # the temporary files were renamed
    capsys.readouterr()


def _user_access(path, mode, *args, **kwargs):
    """os.access as a non-root owner sees it: the owner's permission bits."""
    st = os.stat(path)
    need = (stat.S_IWUSR if mode & os.W_OK else 0) | (stat.S_IXUSR if mode & os.X_OK else 0)
    return st.st_mode & need == need


@pytest.mark.parametrize("name", ALL)
def test_read_only_folder_is_refused_before_the_work(name, dummy, tmp_path, monkeypatch, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    out = ro / "out.json" if name in FILE_COMMANDS else ro
    ro.chmod(0o555)
    if os.geteuid() == 0:  # root writes anyway: ask the permission bits, as a user's os.access does
        monkeypatch.setattr("cordriver.cli._output.os.access", _user_access)
    try:
        rc, errors = _run(_argv(name, dummy, out), capsys)
    finally:
        ro.chmod(0o755)
    assert rc == 1 and len(errors) == 1
    assert f"the folder {ro} is not writable" in errors[0]
    assert list(ro.iterdir()) == []


@pytest.mark.parametrize("name", ALL)
def test_output_under_a_plain_file_is_refused(name, dummy, tmp_path, capsys):
    """A folder that cannot be created (its parent is a file): refused even as root."""
    blocker = tmp_path / "file.txt"
    blocker.write_text("a file")
    out = blocker / "sub" / ("out.json" if name in FILE_COMMANDS else "out")
    rc, errors = _run(_argv(name, dummy, out), capsys)
    assert rc == 1 and len(errors) == 1
    assert "cannot create the folder" in errors[0] and str(out) in errors[0]
    assert blocker.read_text() == "a file"


def test_train_overwrite_keeps_the_old_run_when_the_new_one_fails(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "best.ckpt").write_bytes(b"old model")
    (run / "train.json").write_text("{}")
    before = _snapshot(run)
    rc = main(["train", "--data", str(tmp_path / "missing.pkl"), "-o", str(run), "--overwrite", "-q"])
    assert rc == 1
    after = {p: v for p, v in _snapshot(run).items() if "features" not in p.parts}  # the shared cache
    assert after == before  # nothing moved aside is left behind either
    capsys.readouterr()


def test_replacing_entries_restores_on_failure_and_replaces_on_success(tmp_path):
    from cordriver.cli._output import replacing_entries

    (tmp_path / "a").write_text("old a")
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "x").write_text("old x")
    with pytest.raises(KeyboardInterrupt), replacing_entries(tmp_path, ("a", "d", "new")):
        assert not (tmp_path / "a").exists()
        (tmp_path / "a").write_text("half")
        (tmp_path / "new").write_text("half")
        raise KeyboardInterrupt
    assert (tmp_path / "a").read_text() == "old a" and (tmp_path / "d" / "x").read_text() == "old x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "d"]
    with replacing_entries(tmp_path, ("a", "d")):
        (tmp_path / "a").write_text("new a")
    assert (tmp_path / "a").read_text() == "new a" and not (tmp_path / "d").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]


def _sysfs_unwritable() -> bool:
    import tempfile

    try:
        fd, p = tempfile.mkstemp(dir="/sys")
    except OSError:
        return os.path.isdir("/sys")
    os.close(fd)
    os.unlink(p)
    return False


@pytest.mark.skipif(not _sysfs_unwritable(), reason="needs Linux's /sys, where nobody can create a file")
@pytest.mark.parametrize("name", ["viz scene", "eval", "train", "closedloop"])
def test_a_folder_nobody_can_write_is_refused_even_where_os_access_says_yes(name, dummy, capsys):
    """/sys: os.access(W_OK) is True for root, yet creating a file fails; the probe file finds it."""
    out = "/sys/cordriver-out.json" if name in FILE_COMMANDS else "/sys"
    rc, errors = _run(_argv(name, dummy, out), capsys)
    assert rc == 1 and len(errors) == 1
    assert "cannot write in the folder /sys" in errors[0]
