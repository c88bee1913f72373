"""Strict JSON reading for every file and payload tagdock accepts.

Python's ``json`` takes ``NaN``/``Infinity`` literals, turns ``1e999`` into
``inf``, builds integers of any size and raises ``RecursionError`` (not
``ValueError``) on deep nesting. :func:`loads_strict` refuses all of these with
a ``ValueError`` whose message is one line, so every parser can report bad
input the same way.
"""

from __future__ import annotations

import json
import math
from typing import Any

MAX_INT_DIGITS = 19  # beyond int64: no field of ours is that large


def _constant(name: str) -> float:
    raise ValueError(f"non-finite number {name} is not allowed")


def _float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"number {text[:20]} is too large")
    return value


def _int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise ValueError(f"integer {text[:20]}... is too large")
    return int(text)


def loads_strict(text: str | bytes) -> Any:
    """Parse JSON; ``ValueError`` (one line) for malformed, non-finite, huge or
    too deeply nested input, ``UnicodeDecodeError`` for bytes that are not UTF-8."""
    try:
        return json.loads(text, parse_constant=_constant, parse_float=_float, parse_int=_int)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except RecursionError:
        raise ValueError("JSON is nested too deeply") from None
