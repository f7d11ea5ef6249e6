"""Small file helpers shared by sources and exporters."""

from __future__ import annotations

import pickle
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


def read_pickle(path: str | Path) -> object:
    """Unpickle ``path``; a missing, truncated or foreign file raises :class:`SourceReadError`."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return pickle.load(fh)
    except FileNotFoundError:
        raise SourceReadError(path, "file not found") from None
    except _PICKLE_ERRORS as exc:
        raise SourceReadError(path, f"not a readable pickle ({type(exc).__name__}: {exc})") from None
