"""The output policy of every command that writes (docs/cli.md, "Outputs").

One call, :func:`check_output`, made by each command **before** its work starts:

1. an output that is one of the command's inputs is refused (``os.path.samefile`` where both
   exist, resolved paths otherwise; for a folder output, an input inside one of the entries
   the command writes there counts too);
2. an output that exists is refused unless ``--overwrite`` (or ``--resume``, where the command
   has it) is given;
3. the parent folders are created;
4. the folder written into must accept a file: ``os.access`` says so and a probe file can be
   created and removed there (the probe is what catches read-only file systems, and folders
   that ``os.access`` reports writable for root).

The writes themselves go through :func:`cordriver._io.atomic_path` (a temporary file in the
same folder, renamed at the end), so a failure leaves the old file as it was;
:func:`replacing_entries` does the same for the entries of a run folder (``train``).
Every refusal is an :class:`~cordriver.errors.OutputError` naming the path and the reason,
which ``cordriver.cli.main`` prints as one line (exit status 1).
"""

from __future__ import annotations

import contextlib
import glob
import os
import secrets
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

from cordriver._io import is_url
from cordriver.errors import OutputError

_GLOB_CHARS = ("*", "?", "[")


def input_paths(inputs: Iterable[object]) -> list[Path]:
    """The local paths among a command's inputs (``synthetic:N``, ``scene:...`` and URLs dropped,
    globs expanded; paths that do not exist are kept: they are compared by resolved path)."""
    out: list[Path] = []
    for item in inputs:
        if item is None:
            continue
        text = os.fspath(item) if isinstance(item, os.PathLike) else str(item)
        if not text or is_url(text) or text.startswith(("synthetic:", "scene:")):
            continue
        if any(c in text for c in _GLOB_CHARS):
            out += [Path(p) for p in sorted(glob.glob(text, recursive=True))]
        else:
            out.append(Path(text))
    return out


def same_path(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` name the same file: ``os.path.samefile`` when both exist (hard and
    symbolic links included), equal resolved paths otherwise."""
    if a.exists() and b.exists():
        try:
            return os.path.samefile(a, b)
        except OSError:
            pass
    return a.resolve() == b.resolve()


def _inside(child: Path, folder: Path) -> bool:
    return child.resolve().is_relative_to(folder.resolve())


def check_writable(folder: Path, output: Path) -> None:
    """Raise :class:`OutputError` unless a file can be created in ``folder`` (an existing folder)."""
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(output, f"the folder {folder} is not writable")
    try:
        fd, probe = tempfile.mkstemp(prefix=".cordriver-write-test.", dir=folder)
    except OSError as exc:
        raise OutputError(output, f"cannot write in the folder {folder} ({exc.strerror or exc})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)


def _make_folder(folder: Path, output: Path) -> None:
    if folder.is_dir():
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(output, f"cannot create the folder {folder} ({exc.strerror or exc})") from None


def _flags_text(resume_flag: str | None) -> str:
    return "--overwrite" + (f" (or {resume_flag} to continue it)" if resume_flag else "")


def check_output(
    path: str | os.PathLike,
    *,
    inputs: Iterable[object] = (),
    kind: str = "file",
    entries: Sequence[str] | None = None,
    siblings: Sequence[str | os.PathLike] = (),
    overwrite: bool = False,
    resume: bool = False,
    resume_flag: str | None = None,
) -> Path:
    """Apply the output policy to ``path`` before a command's work starts; returns ``path``.

    Args:
        path: the output file (``kind="file"``) or folder (``kind="folder"``).
        inputs: everything the command reads (files, folders, globs; ``synthetic:N`` and URLs
            are ignored).
        kind: ``"file"`` or ``"folder"``.
        entries: for a folder, the names the command writes in it (files or sub-folders): the
            folder counts as existing when one of them exists, and an input at or under one of
            them is refused. ``None``: the whole folder is the output (any content counts).
        siblings: further files the command writes beside a file output (a summary, a parts
            folder); they are checked against the inputs too.
        overwrite: ``--overwrite`` was given.
        resume: ``--resume`` (or the command's documented reuse of its own output) was given.
        resume_flag: the command's resume flag, named in the message when it has one.

    Raises:
        OutputError: the output is an input, exists without ``overwrite`` / ``resume``, its
            folder cannot be created, or the folder is not writable.
    """
    out = Path(path)
    if is_url(os.fspath(path)):
        raise OutputError(out, "outputs are local paths (write locally, then copy)")
    if kind not in ("file", "folder"):
        raise ValueError(f"kind must be 'file' or 'folder', got {kind!r}")
    ins = input_paths(inputs)
    if kind == "file":
        for target in (out, *map(Path, siblings)):
            for p in ins:
                if same_path(target, p):
                    raise OutputError(out, f"is the input {p}; choose another output path")
        if out.is_dir():
            raise OutputError(out, "is a folder; give a file path")
        if out.exists() and not (overwrite or resume):
            raise OutputError(out, f"exists; pass {_flags_text(resume_flag)} to replace it")
        folder = out.parent
    else:
        if out.exists() and not out.is_dir():
            raise OutputError(out, "exists and is not a folder")
        targets = [out] if entries is None else [out / e for e in entries]
        for p in ins:
            if same_path(out, p):
                raise OutputError(out, f"is the input {p}; choose another output folder")
            for t in targets:
                if same_path(t, p) or _inside(p, t):
                    raise OutputError(out, f"would overwrite the input {p}; choose another output folder")
        if out.is_dir() and not (overwrite or resume):
            existing = (
                next(iter(out.iterdir()), None)
                if entries is None
                else next((t for t in targets if t.exists()), None)
            )
            if existing is not None:
                raise OutputError(
                    out, f"already holds {existing.name}; pass {_flags_text(resume_flag)} to replace it"
                )
        folder = out
    _make_folder(folder, out)
    check_writable(folder, out)
    return out


@contextlib.contextmanager
def replacing_entries(folder: str | os.PathLike, entries: Sequence[str]) -> Iterator[Path]:
    """Move the existing ``entries`` of ``folder`` aside while the block writes new ones.

    On success the old entries are deleted; on an error (or ``KeyboardInterrupt``) the new
    ones are removed and the old ones put back, so a failed ``--overwrite`` run leaves the
    previous run as it was. Yields ``folder``.
    """
    folder = Path(folder)
    aside = folder / f".previous.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    moved: list[str] = []
    for name in entries:
        if (folder / name).exists():
            aside.mkdir(exist_ok=True)
            os.replace(folder / name, aside / name)
            moved.append(name)
    try:
        yield folder
    except BaseException:
        for name in entries:
            _remove(folder / name)
        for name in moved:
            os.replace(aside / name, folder / name)
        raise
    finally:
        if aside.exists():
            shutil.rmtree(aside, ignore_errors=True)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


__all__ = ["check_output", "check_writable", "input_paths", "replacing_entries", "same_path"]
