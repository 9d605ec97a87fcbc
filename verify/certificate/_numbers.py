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


#: How a number of each kind is printed in a sentence (:func:`said`): on its proven side.
_SAID_ROUNDING = {"upper_bound": decimal.ROUND_CEILING, "lower_bound": decimal.ROUND_FLOOR,
                  "estimate": decimal.ROUND_HALF_EVEN}


def said(value: Any, kind: str, digits: int = 4, percent: bool = False) -> str:
    """A number as a sentence of a certificate, a report or the index prints it, on its proven
    side (docs/design.md section 6, "Numbers in sentences"): an upper bound rounded up, a lower
    bound rounded down, to ``digits`` significant digits; an estimate to the nearest; an exact
    value or a stated assumption exactly (the shortest decimal that reads back as the same float).

    The rounding is done on the float's exact binary value (``decimal``), so a printed upper
    bound is never below ``value`` and a printed lower bound never above it. ``percent`` prints
    ``100 value`` followed by "%", rounded the same way (one decimal for bounds and estimates;
    two significant digits below 0.1%, so that a small share is not printed as 0.0%, in
    scientific notation below 0.0001%: "1.4e-17%").
    Values that are not finite numbers are shown as by :func:`show`.
    """
    parsed = number(value)
    if parsed is None or not math.isfinite(parsed):
        return show(value)
    exact = decimal.Decimal(parsed) * (100 if percent else 1)
    mode = _SAID_ROUNDING.get(kind)
    if mode is None:  # exact or assumption: the shortest decimal that is this float
        text = _plain(decimal.Decimal(repr(parsed)) * (100 if percent else 1))
    elif percent and 0 < abs(exact) < decimal.Decimal("0.1"):  # a small share: two significant digits, "0.0021%"
        rounded = decimal.Context(prec=2, rounding=mode).plus(exact)
        text = format(rounded, "f") if abs(rounded) >= decimal.Decimal("1e-4") else _plain(rounded)  # "1.4e-17%"
    elif percent:  # one decimal, kept: "20.0%"
        text = format(exact.quantize(decimal.Decimal("0.1"), rounding=mode), "f")
    else:
        text = _plain(decimal.Context(prec=digits, rounding=mode).plus(exact))
    return text + ("%" if percent else "")


def _plain(value: decimal.Decimal) -> str:
    """``value`` without trailing zeros: positional between 1e-4 and 1e6, else scientific."""
    if value == 0:
        return "0"
    value = value.normalize()
    if decimal.Decimal("1e-4") <= abs(value) < decimal.Decimal("1e6"):
        return format(value, "f")
    mantissa, exponent = format(value, "e").split("e")
    return f"{mantissa}e{int(exponent):+03d}"


def show(value: Any, digits: int = 4) -> str:
    """A value for the eye that is not a bound (a setting, a count, a size): 4 significant
    digits, "n/a" for null, ∞ for "inf". Bounds and estimates are printed by :func:`said`."""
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


def sentence(text: str) -> str:
    """``text`` with a capital first letter."""
    return text[:1].upper() + text[1:]
