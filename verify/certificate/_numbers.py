"""Numbers in certificates: JSON has no infinity or NaN, so they are written as strings; and the
values a certificate records are rounded, in the direction that keeps them true, to a precision
that does not depend on the CPU.

:func:`json_safe` writes them, :func:`number` reads any certificate value back as a float.
:func:`canonical` rounds a term's value, :func:`rounded_outward` an array of bounds (the grid
proof file's) to a number of bits (docs/design.md section 6, "Canonical values"): bounds
computed on another CPU or with another BLAS, SIMD kernel or torch differ in their last bits
(``tanh``, ``exp`` and dot products round differently), and :data:`SIGNIFICANT_DIGITS`
significant digits hide such differences (relative 1e-16 to 1e-11) except at the rare value
that lies that close to a rounding boundary.
"""
from __future__ import annotations

import decimal
import math
from typing import Any, Mapping

import numpy as np

_NON_FINITE = ("inf", "-inf", "nan")

#: Significant decimal digits of every bound and estimate a certificate records.
SIGNIFICANT_DIGITS = 6

#: How each kind of term is rounded (:func:`canonical`): bounds outward, estimates to the
#: nearest; exact values and stated assumptions are recorded as they are.
ROUNDING = {"upper_bound": "up", "lower_bound": "down", "estimate": "nearest"}


def round_significant(value: float, digits: int, direction: str = "nearest") -> float:
    """The float nearest to ``value`` rounded to ``digits`` significant decimal digits: to the
    nearest such decimal, or to the nearest one above (``"up"``) or below (``"down"``) that
    still lies on that side of ``value`` once read back as a float. Idempotent, monotone, and
    computed exactly (``decimal``), so the same on every machine; non-finite values pass."""
    if not math.isfinite(value) or value == 0.0:
        return value
    context = decimal.Context(prec=digits, rounding=decimal.ROUND_HALF_EVEN)
    nearest = context.plus(decimal.Decimal(value))
    rounded = float(nearest)
    if direction == "up" and rounded < value:
        rounded = float(context.next_plus(nearest))
    elif direction == "down" and rounded > value:
        rounded = float(context.next_minus(nearest))
    return rounded


def round_to_multiple(value: float, step: str, direction: str) -> float:
    """``value`` rounded ``"up"`` or ``"down"`` to a multiple of the decimal ``step`` (a string,
    so that the step is exact): for a bound whose small values are rounding noise. Read back as a
    float, the multiple stays on its side of ``value`` (rounding to floats is monotone)."""
    if not math.isfinite(value):
        return value
    mode = decimal.ROUND_CEILING if direction == "up" else decimal.ROUND_FLOOR
    return float(decimal.Decimal(value).quantize(decimal.Decimal(step), rounding=mode))


def canonical(value: float, kind: str) -> float:
    """A term's value as a certificate records it: bounds rounded outward, estimates to the
    nearest, to :data:`SIGNIFICANT_DIGITS` significant digits (:data:`ROUNDING`)."""
    direction = ROUNDING.get(kind)
    return value if direction is None else round_significant(value, SIGNIFICANT_DIGITS, direction)


def rounded_outward(values: np.ndarray, bits: int, up: bool) -> np.ndarray:
    """``values`` rounded up (or down) to ``bits`` significant bits, exactly: the trailing bits of
    the float64 encoding are cleared, which truncates toward zero, and where that went the wrong
    way one unit of the last kept bit is added to the magnitude. Non-finite values pass."""
    v = np.ascontiguousarray(values, dtype=np.float64)
    encoded = v.view(np.int64)
    unit = np.int64(1) << np.int64(52 - (bits - 1))
    truncated = encoded & ~(unit - np.int64(1))
    wrong_way = ((v > 0) if up else (v < 0)) & (truncated != encoded)
    out = np.where(wrong_way, truncated + unit, truncated).view(np.float64)
    return np.where(np.isfinite(v), out, v)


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
