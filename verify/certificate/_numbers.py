"""Numbers in certificates: JSON has no infinity or NaN, so they are written as strings.

:func:`json_safe` writes them, :func:`number` reads any certificate value back as a float.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

_NON_FINITE = ("inf", "-inf", "nan")


def json_safe(value: Any) -> Any:
    """``value`` as plain JSON data: non-finite floats as the strings "inf", "-inf", "nan"."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def number(value: Any) -> float | None:
    """A certificate value as a float: numbers and the strings "inf", "-inf", "nan"; else None
    (booleans, null, other strings, containers)."""
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str) and value in _NON_FINITE:
        return float(value)
    return None


def show(value: Any, digits: int = 4) -> str:
    """A value for the eye: 4 significant digits, "n/a" for null, ∞ for "inf"."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    parsed = number(value)
    if parsed is None:
        if isinstance(value, (list, tuple)):
            return "[" + ", ".join(show(v, digits) for v in value) + "]"
        return str(value)
    if math.isnan(parsed):
        return "NaN"
    if math.isinf(parsed):
        return "∞" if parsed > 0 else "−∞"
    if isinstance(value, int) or (parsed.is_integer() and abs(parsed) < 1e6):
        return str(int(parsed))
    return f"{parsed:.{digits}g}"


def full(value: Any) -> str:
    """The exact value (shown as a tooltip): repr of a float, else as :func:`show`."""
    return repr(float(value)) if isinstance(value, float) else show(value, 17)


def percent(value: Any) -> str:
    """A share as a percentage with one decimal (as :func:`show` where it is not a finite number)."""
    parsed = number(value)
    if parsed is None or not math.isfinite(parsed):
        return show(value)
    return f"{100 * parsed:.1f}%"


def sentence(text: str) -> str:
    """``text`` with a capital first letter."""
    return text[:1].upper() + text[1:]
