"""Canonical values: every bound and estimate a certificate records is rounded, in the direction
that keeps it true, so that last-bit differences between CPUs and libraries do not show.

tests/test_bundled.py runs coils-verify on the bundled models with other CPU kernels and requires
the bundled certificates and proof files byte for byte.
"""
from __future__ import annotations


import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from verify.bounds._cells import PROOF_BOUND_BITS
from verify.certificate import Term
from verify.certificate._numbers import (SIGNIFICANT_DIGITS, canonical, round_significant, round_to_multiple,
                                         rounded_outward)

FINITE = st.floats(allow_nan=False, allow_infinity=False)


def _digits(value: float) -> int:
    """Significant decimal digits of the shortest decimal that reads back as ``value``."""
    mantissa = repr(abs(value)).split("e")[0].replace(".", "").strip("0")
    return len(mantissa)


@given(FINITE)
def test_rounding_up_and_down_brackets_the_value_exactly_at_six_digits(value):
    up, down, nearest = (round_significant(value, SIGNIFICANT_DIGITS, d) for d in ("up", "down", "nearest"))
    assert down <= value <= up and down <= nearest <= up  # comparisons of floats are exact
    for rounded in (up, down, nearest):  # beyond the largest float, up is inf (and down -inf)
        assert _digits(rounded) <= SIGNIFICANT_DIGITS or not np.isfinite(rounded)
        assert round_significant(rounded, SIGNIFICANT_DIGITS, "up") == rounded  # idempotent in every mode
        assert round_significant(rounded, SIGNIFICANT_DIGITS, "down") == rounded
    if value != 0.0 and np.isfinite(up - down):
        assert abs(up - down) <= 10.0 ** (1 - SIGNIFICANT_DIGITS) * abs(value) * (1 + 1e-12)


@given(FINITE, FINITE)
def test_rounding_is_monotone(a, b):
    a, b = min(a, b), max(a, b)
    for direction in ("up", "down", "nearest"):
        assert round_significant(a, 6, direction) <= round_significant(b, 6, direction)


def test_terms_are_rounded_by_their_kind_and_exact_values_are_kept():
    value = 5.993831402314168
    assert Term(value, "upper_bound", "m").value == 5.99384
    assert Term(value, "lower_bound", "m").value == 5.99383
    assert Term(value, "estimate", "m").value == 5.99383
    assert Term(value, "exact", "m").value == value
    assert Term(value, "assumption", "m").value == value
    assert Term(float("inf"), "upper_bound", "m").value == float("inf") and Term(None, "estimate", "m").value is None
    again = Term(Term(value, "upper_bound", "m").value, "upper_bound", "m")  # as read back from JSON
    assert again.value == 5.99384
    assert canonical(0.1 + 0.2, "lower_bound") == 0.3  # 0.1 + 0.2 lies above 0.3 (the float)
    assert canonical(0.1 + 0.2, "upper_bound") == 0.300001


@given(st.floats(min_value=-1e6, max_value=1e6))
def test_a_multiple_of_a_decimal_step_is_on_the_right_side(value):
    up, down = round_to_multiple(value, "0.01", "up"), round_to_multiple(value, "1e-9", "down")
    assert down <= value <= up
    assert up - value <= 0.01 * (1 + 1e-9) + abs(value) * 1e-15


def test_proof_bounds_rounded_outward_keep_ten_bits():
    rng = np.random.default_rng(0)
    values = rng.normal(size=20_000) * np.exp(rng.normal(size=20_000) * 20)
    values[:4] = (0.0, 1.0, -np.inf, np.inf)
    up, down = rounded_outward(values, PROOF_BOUND_BITS, up=True), rounded_outward(values, PROOF_BOUND_BITS, up=False)
    assert (down <= values).all() and (values <= up).all()
    finite = np.isfinite(values) & (values != 0)
    assert np.max((up[finite] - down[finite]) / np.abs(values[finite])) <= 2.0**-9 * (1 + 1e-12)
    mantissas = np.frexp(up[finite])[0] * 2**10
    assert np.array_equal(mantissas, np.round(mantissas))  # at most 10 significant bits
    assert np.array_equal(rounded_outward(up, PROOF_BOUND_BITS, up=True), up) and np.array_equal(up[:4], values[:4])
