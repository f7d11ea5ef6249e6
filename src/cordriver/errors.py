"""Library exceptions and warnings: one place, so callers can catch them by type."""

from __future__ import annotations


class CordriverError(Exception):
    """Base class of every error raised by cordriver."""


class InputError(CordriverError, ValueError):
    """Input with a wrong shape, dtype, value range or content."""


class SourceReadError(CordriverError):
    """A data file that cannot be read; the message names the file and the reason."""

    def __init__(self, path: object, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class OutputError(CordriverError):
    """An output that must not or cannot be written (an input, an existing file, a read-only
    folder); the message names the path and the reason."""

    def __init__(self, path: object, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class SolverError(CordriverError):
    """A solver input that cannot be solved meaningfully (for example NaN data)."""


class DataQualityWarning(UserWarning):
    """A known quirk of a data source was found and fixed; the message says which."""
