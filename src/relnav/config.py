"""One rule for the values of configuration files and options: scenario files, landing scenarios, sweep specs and
``relnav estimate --gain NAME=VALUE``.

:func:`convert` checks and converts a parsed value (from TOML, or from option text through :func:`parse_text`) to
a type annotation; :func:`check_table` does a table of named values; :func:`unknown_keys` and
:func:`check_unknown_keys` report every unknown key of a file at once, each with the closest known name.  Every
error is a one-line :class:`~relnav.errors.ConfigError` (or the ``error`` type asked for) naming the key.

The rule, per annotation:

- ``float``: an integer or a float, not a boolean; the strings ``inf``, ``-inf``, ``nan`` too (the spelling
  ``to_dict`` gives non-finite values), unless ``finite=True``;
- ``int``: an integer, not a boolean, within ``[low, high]`` (default: the 64-bit range TOML integers have);
- ``bool``: ``true``/``false`` only;
- ``str``: a string, one of ``choices`` when given;
- ``tuple[float, float, float]`` (fixed length) or ``tuple[X, ...]``: a list, each item by the rule of its type;
- ``dict[...]``: a table (copied); a dataclass: a table of its fields (see :func:`build`); anything else passes.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence

from .errors import ConfigError, InputError

#: the integer range of TOML (64-bit signed), the default bounds of an ``int`` value
INT64 = (-(2**63), 2**63 - 1)
#: strings accepted for a float: the non-finite values as ``to_dict`` writes them
_NON_FINITE = ("inf", "+inf", "-inf", "nan")

Error = type[InputError]


def closest(name: str, known: Sequence[str]) -> str | None:
    """The known name a misspelt ``name`` most likely means (same letters in another case, else difflib's
    closest), or None."""
    same = [k for k in known if k.lower() == name.lower() and k != name]
    close = same or difflib.get_close_matches(name, list(known), n=1)
    return close[0] if close else None


def convert(
    value: Any,
    typ: Any,
    *,
    where: str,
    finite: bool = False,
    low: float | None = None,
    high: float | None = None,
    choices: Sequence[str] | None = None,
    error: Error = ConfigError,
) -> Any:
    """``value`` checked and converted to the annotation ``typ`` by the rule of the module docstring; ``where``
    (the dotted key) is named in the error."""
    if typ is bool:
        if not isinstance(value, bool):
            raise error(f"expected true/false, got {value!r}", where=where)
        return value
    if typ is float:
        return _float(value, where, finite, low, high, error)
    if typ is int:
        return _int(value, where, low, high, error)
    if typ is str:
        if not isinstance(value, str):
            raise error(f"expected a string, got {value!r}", where=where)
        if choices is not None and value not in choices:
            raise error(f"expected one of {', '.join(choices)}, got {value!r}", where=where)
        return value
    origin = typing.get_origin(typ)
    if origin is tuple:
        return _tuple(value, typ, where, finite, error)
    if origin is dict:
        if not isinstance(value, dict):
            raise error(f"expected a table, got {value!r}", where=where)
        return dict(value)
    return value


def _float(v: Any, where: str, finite: bool, low: float | None, high: float | None, error: Error) -> float:
    text_ok = isinstance(v, str) and v.lower() in _NON_FINITE and not finite
    if not text_ok and (isinstance(v, bool) or not isinstance(v, (int, float))):
        raise error(f"expected a {'finite ' if finite else ''}number, got {v!r}", where=where)
    x = float(v)
    if finite and not math.isfinite(x):
        raise error(f"expected a finite number, got {v!r}", where=where)
    if (low is not None and not x >= low) or (high is not None and not x <= high):
        raise error(f"expected a number in [{low}, {high}], got {v!r}", where=where)
    return x


def _int(v: Any, where: str, low: float | None, high: float | None, error: Error) -> int:
    lo, hi = (INT64[0] if low is None else low), (INT64[1] if high is None else high)
    if isinstance(v, bool) or not isinstance(v, int):
        raise error(f"expected an integer{f' >= {low}' if low is not None else ''}, got {v!r}", where=where)
    if not lo <= v <= hi:
        bound = f">= {lo}" if v < lo else f"<= {hi}"
        raise error(f"expected an integer {bound}, got {v!r}", where=where)
    return int(v)


def _tuple(v: Any, typ: Any, where: str, finite: bool, error: Error) -> tuple[Any, ...]:
    args = typing.get_args(typ)
    if not isinstance(v, (list, tuple)):
        raise error(f"expected a list, got {v!r}", where=where)
    if len(args) == 2 and args[1] is Ellipsis:
        args = (args[0],) * len(v)
    elif len(v) != len(args):
        raise error(f"expected {len(args)} values, got {len(v)}", where=where)
    return tuple(
        convert(x, a, where=f"{where}[{i}]", finite=finite, error=error) for i, (a, x) in enumerate(zip(args, v))
    )


# ------------------------------------------------------------------------------------------- option text

#: an integer in option text: at most 18 digits (within the compiled kernel's int64 whatever the digits)
_INT_TEXT = re.compile(r"[+-]?[0-9]+")
MAX_INT_DIGITS = 18


def parse_text(text: str, typ: Any, *, where: str, error: Error = InputError) -> Any:
    """Option text (``--gain k_R=2.5``) parsed as its file value would be, then :func:`convert`-ed to ``typ``:
    numbers as in data files (:data:`relnav.io._NUMBER`: no ``1_0``, ``0x10``, ``inf``), booleans ``true``/
    ``false`` (or ``1``/``0``, any case), vectors ``x,y,z`` (``;`` also separates)."""
    from .io import _NUMBER

    s = text.strip()
    if typ is bool:
        if s.lower() not in ("true", "false", "1", "0"):
            raise ValueError(text)
        value: Any = s.lower() in ("true", "1")
    elif typ is int:
        if not _INT_TEXT.fullmatch(s):
            raise ValueError(text)
        if len(s.lstrip("+-")) > MAX_INT_DIGITS:
            raise error(f"an integer of at most {MAX_INT_DIGITS} digits, got {len(s.lstrip('+-'))} digits", where=where)
        value = int(s)
    elif typing.get_origin(typ) is tuple:
        parts = [x.strip() for x in s.replace(";", ",").split(",") if x.strip()]
        if not all(_NUMBER.fullmatch(x) for x in parts):
            raise error(f"expected comma-separated numbers, got {text!r}", where=where)
        value = [float(x) for x in parts]
        n = len(typing.get_args(typ))
        if len(value) != n or not all(math.isfinite(x) for x in value):
            raise error(f"expected {n} finite numbers, got {text!r}", where=where)
    elif typ is float:
        if not _NUMBER.fullmatch(s):
            raise ValueError(text)
        value = float(s)
    else:
        value = s
    return convert(value, typ, where=where, error=error)


# ------------------------------------------------------------------------------------------------ tables


def check_table(data: Any, hints: Mapping[str, Any], where: str) -> dict[str, Any]:
    """A table of named values (``[gains]``: the ObserverParams fields), each converted by its annotation in
    ``hints``; not a table, or an unknown key, is a :class:`ConfigError` naming the key."""
    if not isinstance(data, dict):
        raise ConfigError("must be a table", where=where)
    out = {}
    for k, v in data.items():
        key = f"{where}.{k}"
        if k not in hints:
            raise ConfigError(
                f"unknown key{did_you_mean(k, list(hints))} (known: {', '.join(sorted(hints))})", where=key
            )
        out[k] = convert(v, hints[k], where=key)
    return out


def did_you_mean(name: str, known: Sequence[str]) -> str:
    """`` (did you mean X?)`` for a misspelt name, else ``""``."""
    close = closest(name, known)
    return f" (did you mean {close}?)" if close else ""


def unknown_keys(
    cls: type,
    data: Any,
    path: str = "",
    tables: Mapping[str, Any] | None = None,
    extra: Mapping[type, frozenset[str]] | None = None,
) -> list[tuple[str, list[str]]]:
    """Every key of the TOML table ``data`` that the dataclass ``cls`` has no field for, nested tables included:
    ``(dotted key, the keys known there)`` in file order.  ``tables`` names top-level tables checked against
    another dataclass or a set of names (``gains``: the ObserverParams fields); ``extra`` gives keys a nested
    dataclass's table may hold besides its fields (an IMU table's ``preset``)."""
    if not isinstance(data, dict):
        return []  # a wrong type is reported by the conversion
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    out: list[tuple[str, list[str]]] = []
    for k, v in data.items():
        key = f"{path}.{k}" if path else k
        special = (tables or {}).get(k) if not path else None
        if k not in names:
            out.append((key, names))
        elif isinstance(special, (set, frozenset)):
            out += [(f"{key}.{o}", sorted(special)) for o in (v if isinstance(v, dict) else {}) if o not in special]
        elif special is not None:
            out += unknown_keys(special, v, key, extra=extra)
        elif dataclasses.is_dataclass(hints[k]):
            allowed = (extra or {}).get(hints[k], frozenset())
            if allowed and isinstance(v, dict):
                v = {o: x for o, x in v.items() if o not in allowed}
            out += unknown_keys(hints[k], v, key, extra=extra)
    return out


def check_unknown_keys(
    path: str | Path | None, unknown: Sequence[tuple[str, Sequence[str]]], *, known: Sequence[str] | None = None
) -> None:
    """A :class:`ConfigError` naming the file and every unknown key (with the closest known one), if any.  One
    unknown key is given with the keys known there (sorted); ``known`` lists the keys after several too, in its
    own order (a sweep spec's top-level keys)."""
    if not unknown:
        return
    items = [key + did_you_mean(key.rsplit(".", 1)[-1], names) for key, names in unknown]
    where = str(path) if path is not None else None
    listed = list(known) if known is not None else sorted(unknown[0][1]) if len(unknown) == 1 else None
    tail = f"; known: {', '.join(listed)}" if listed is not None else ""
    if len(unknown) == 1:
        raise ConfigError(f"unknown key {items[0]}{tail}", where=where)
    raise ConfigError(f"{len(unknown)} unknown keys: {', '.join(items)}{tail}", where=where)


__all__ = [
    "INT64",
    "check_table",
    "check_unknown_keys",
    "closest",
    "convert",
    "did_you_mean",
    "parse_text",
    "unknown_keys",
]
