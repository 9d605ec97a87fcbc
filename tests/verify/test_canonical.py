"""Canonical values: every bound and estimate a certificate records is rounded, in the direction
that keeps it true, so that last-bit differences between CPUs and libraries do not show.

The slow tests run coils-verify on the bundled models with numpy's SIMD dispatch, OpenBLAS's
kernel and torch's CPU capability switched to older ones, as another CPU would have them, and
require the bundled certificates, byte for byte (timings aside), and their proof files.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from verify.bounds._cells import PROOF_BOUND_BITS
from verify.certificate import Term
from verify.certificate._numbers import (SIGNIFICANT_DIGITS, canonical, round_significant, round_to_multiple,
                                         rounded_outward)

ROOT = Path(__file__).resolve().parents[2]
FINITE = st.floats(allow_nan=False, allow_infinity=False)
#: What another x86-64 CPU changes: numpy's SIMD kernels (tanh, exp, sin, ...), OpenBLAS's dot
#: product kernels, torch's vectorised kernels and MKL's instruction set.
OTHER_CPU = {"NPY_DISABLE_CPU_FEATURES": "X86_V3", "OPENBLAS_CORETYPE": "Sandybridge",
             "ATEN_CPU_CAPABILITY": "default", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2"}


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


@pytest.mark.slow
@pytest.mark.parametrize("name", ["vanderpol", "pendulum", "bicycle", "unicycle"])
def test_bundled_certificate_is_reproduced_with_another_cpus_kernels(name, tmp_path):
    """A bundled certificate (every check: Lipschitz SDPs, data terms, the grid proof, stability)
    from coils-verify under :data:`OTHER_CPU`; without canonical values every bound of Van der
    Pol's differed in its last digits, and the proof's hash too. (The cart-pole's takes half an
    hour; its canonical values are those of the others.)"""
    out = tmp_path / "certificate.json"
    environment = {**os.environ, **OTHER_CPU}
    code = subprocess.run([sys.executable, "-m", "verify.commands._verify", f"reports/{name}/model.pt", "--system",
                           name, "--json", str(out), "--quiet"], cwd=ROOT, env=environment, timeout=1800).returncode
    assert code in (0, 1, 3)
    again, shipped = json.loads(out.read_text()), json.loads((ROOT / "reports" / name / "certificate.json").read_text())
    for document in (again, shipped):
        document.pop("timings")
    assert again == shipped
    proof = "certificate.grid.proof.npy"
    assert (tmp_path / proof).read_bytes() == (ROOT / "reports" / name / proof).read_bytes()
