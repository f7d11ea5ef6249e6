"""Small file helpers shared by sources, stores, exporters and the CLI.

Atomic writes: :func:`atomic_path` gives a temporary path beside the target; whatever is
written there replaces the target in one rename (``os.replace``) when the block ends without
an error and is removed otherwise, so a reader never sees a half-written file and a killed
job leaves either the old file or the new one (plus, at worst, a ``.NAME.*.tmp`` file).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import re
import secrets
from collections.abc import Iterator
from pathlib import Path

from cordriver.errors import SourceReadError

_PICKLE_ERRORS = (
    pickle.UnpicklingError,
    EOFError,
    AttributeError,
    ImportError,
    IndexError,
    ValueError,
    TypeError,
)


_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*://")


def is_url(path: object) -> bool:
    """Whether ``path`` is an fsspec URL (``s3://``, ``gs://``, ``file://``, ``memory://`` ...)."""
    return isinstance(path, str) and _URL.match(path) is not None


def open_binary(path: str | os.PathLike):
    """``open(path, "rb")``, or ``fsspec.open(url, "rb")`` for a URL (credentials come from the
    file system's own configuration: environment, config files, instance roles)."""
    if is_url(path):
        import fsspec

        return fsspec.open(path, "rb").open()
    return open(path, "rb")


class _StandInUnpickler(pickle.Unpickler):
    """An unpickler that resolves some ``(module, name)`` pairs to given stand-in classes."""

    def __init__(self, fh, stand_ins: dict[tuple[str, str], object]) -> None:
        super().__init__(fh)
        self._stand_ins = stand_ins

    def find_class(self, module: str, name: str):
        if (module, name) in self._stand_ins:
            return self._stand_ins[(module, name)]
        return super().find_class(module, name)


def read_pickle(path: str | Path, stand_ins: dict[tuple[str, str], object] | None = None) -> object:
    """Unpickle ``path`` (a local path or an fsspec URL); a missing, truncated or foreign file
    raises :class:`SourceReadError`. ``stand_ins`` maps ``(module, class name)`` references of
    the file (classes of the script that wrote it) to classes that stand in for them."""
    path = path if is_url(path) else Path(path)
    try:
        with open_binary(path) as fh:
            if stand_ins:
                return _StandInUnpickler(fh, stand_ins).load()
            return pickle.load(fh)
    except FileNotFoundError:
        raise SourceReadError(path, "file not found") from None
    except OSError as exc:  # a directory, no permission, an I/O error
        raise SourceReadError(path, f"cannot be read ({type(exc).__name__}: {exc.strerror})") from None
    except _PICKLE_ERRORS as exc:
        raise SourceReadError(path, f"not a readable pickle ({type(exc).__name__}: {exc})") from None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary path in ``path``'s folder that replaces ``path`` when the block succeeds.

    The temporary name is ``.<name>.<pid>.<random>.tmp`` (unique across processes and
    threads; with ``keep_suffix`` it ends in ``path``'s suffix, for writers that pick the
    format by it); it is created by whoever writes it, with the usual permissions. On an error
    (or ``KeyboardInterrupt``) inside the block the temporary file is removed and the error
    propagates; ``path`` is left as it was.

    Example:
        >>> with atomic_path("table.parquet") as tmp:  # doctest: +SKIP
        ...     pyarrow.parquet.write_table(table, tmp)
    """
    path = Path(path)
    tmp = path.with_name(
        f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp" + (path.suffix if keep_suffix else "")
    )
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`); returns ``path``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_path`); returns ``path``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path
