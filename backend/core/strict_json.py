"""Strict JSON parsing for everything DexStudio reads from outside (REST bodies, experiment
files, JSON demo files).

Python's `json` accepts `NaN`, `Infinity`, numbers that overflow a 64-bit float (`1e309`
becomes inf) and integers of any size. A stored NaN makes every later JSON response that holds
it invalid (strict JSON has no NaN), and an integer beyond 2⁶³ fails in SQLite; both are
refused here, with a `StrictJSONError` naming the value and where it stood. Must not import FastAPI or the
store.
"""

from __future__ import annotations

import json
import math
from typing import Any

#: SQLite's INTEGER range (what every stored number must fit).
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
_ECHO = 40  # characters of a refused number shown in the error


class StrictJSONError(ValueError):
    """Valid JSON holding a number DexStudio refuses; `path` locates it (keys and indices)."""

    def __init__(self, path: tuple[str | int, ...], message: str) -> None:
        super().__init__(message)
        self.path = path
        self.message = message


class _OutOfRange:
    """An integer literal outside int64, kept as its text (Python would convert up to 4300
    digits and refuse more with a ValueError that does not say where)."""

    def __init__(self, text: str) -> None:
        self.text = text


def _int(text: str) -> int | _OutOfRange:
    if len(text) <= 20:
        value = int(text)
        if INT64_MIN <= value <= INT64_MAX:
            return value
    return _OutOfRange(text)


def _short(text: str) -> str:
    return text if len(text) <= _ECHO else f"{text[:_ECHO]}… ({len(text)} digits)"


def _refusal(value: Any, path: tuple[str | int, ...]) -> StrictJSONError | None:
    """The first refused number in `value` (depth first), or None."""
    if isinstance(value, float) and not math.isfinite(value):
        what = ("NaN" if math.isnan(value) else
                "an infinite number (or one beyond 1.8e308, what a 64-bit float holds)")
        return StrictJSONError(path, f"{what} is not a number DexStudio accepts: send a "
                                     "finite number or null")
    if isinstance(value, _OutOfRange):
        return StrictJSONError(path, f"integer {_short(value.text)} is outside [-2^63, 2^63 - 1]")
    if isinstance(value, dict):
        for key, item in value.items():
            found = _refusal(item, (*path, key))
            if found is not None:
                return found
    elif isinstance(value, list):
        for index, item in enumerate(value):
            found = _refusal(item, (*path, index))
            if found is not None:
                return found
    return None


def check_numbers(value: Any) -> Any:
    """`value` (parsed JSON or YAML) if it holds no refused number, else StrictJSONError."""
    refused = _refusal(value, ())
    if refused is not None:
        raise refused
    return value


def strict_loads(data: bytes | str) -> Any:
    """`json.loads` that refuses NaN/Infinity, float overflow (1e309) and integers beyond
    int64 with a StrictJSONError locating the first of them; malformed JSON raises
    json.JSONDecodeError as usual."""
    return check_numbers(json.loads(data, parse_int=_int))
