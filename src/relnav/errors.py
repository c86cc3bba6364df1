"""Typed errors raised by relnav.

Every error a user can trigger with bad data is an :class:`InputError` (a ``ValueError``), raised
*before* any state is touched, so a caught error leaves an observer exactly as it was.
"""

from __future__ import annotations


class RelnavError(Exception):
    """Base class of relnav's own errors."""


class InputError(RelnavError, ValueError):
    """A measurement, parameter or file that cannot be used (NaN, wrong shape, bad time stamp...).

    ``where`` names the offending field (a CSV column, an argument) and ``row`` the CSV row (1-based,
    header = row 1) when the error comes from a file.
    """

    def __init__(self, message: str, *, where: str | None = None, row: int | None = None) -> None:
        super().__init__(message)
        self.where = where
        self.row = row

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
