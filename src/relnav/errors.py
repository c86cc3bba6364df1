"""Typed errors raised by relnav.

Every error a user can trigger with bad data is an :class:`InputError` (a ``ValueError``), raised
*before* any state is touched, so a caught error leaves an observer exactly as it was.
"""

from __future__ import annotations


#: the ``InputError.reason`` codes relnav sets, and what each means
REASONS = {
    "unknown_output_format": "an output name whose extension is not a format relnav writes",
    "missing_columns": "a table without columns it must have",
    "non_finite": "an infinite or NaN value where a number is needed",
    "damaged_file": "a file its reader cannot decode (truncated, corrupt)",
}


class RelnavError(Exception):
    """Base class of relnav's own errors."""


class InputError(RelnavError, ValueError):
    """A measurement, parameter or file that cannot be used (NaN, wrong shape, bad time stamp...).

    ``where`` names the offending field (a CSV column, an argument) and ``row`` the CSV row (1-based,
    header = row 1) when the error comes from a file.  ``reason`` is a short code for callers that must tell
    one kind of error from another without reading the message (see :data:`REASONS`); None when no caller
    needs to.
    """

    #: class default, so that a subclass setting its own ``reason`` before calling ``__init__`` keeps it
    #: (:class:`relnav.filecheck.DamagedFileError` holds its reader's one-line text there)
    reason: str | None = None

    def __init__(
        self, message: str, *, where: str | None = None, row: int | None = None, reason: str | None = None
    ) -> None:
        super().__init__(message)
        self.where = where
        self.row = row
        if reason is not None:
            self.reason = reason

    def __str__(self) -> str:
        msg = super().__str__()
        parts = []
        if self.row is not None:
            parts.append(f"row {self.row}")
        if self.where is not None:
            parts.append(f"column {self.where}" if self.row is not None else self.where)
        return f"{', '.join(parts)}: {msg}" if parts else msg


class ConfigError(InputError):
    """A scenario or configuration file with an unknown key or a value of the wrong type."""
