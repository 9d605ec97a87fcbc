"""Stated bounds of f's rate of change that the data contradict are refused.

A difference quotient of two samples is a lower bound of every Lipschitz constant of f on a
convex set holding both: never above the true constant of a linear map, and a stated L_f (or a
stated per-box bound) below one fails the checks that would rest on it, naming both numbers.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from hypothesis import given, settings as hypothesis_settings, strategies as st

import coils
from coils.data import Dataset
from conftest import CLOSED_FORM_SETTINGS
from verify._settings import VerifySettings
from verify.bounds._quotients import difference_quotients
from verify.checks._local_data import local_data_check
from verify.checks._theorem2 import theorem2_check

LOCAL = VerifySettings(local_initial=16, local_max_cells=3000, max_boxes=800, excluded_fraction=0.2)


@hypothesis_settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 0.3))
def test_quotients_of_a_linear_map_are_never_above_its_norm_and_come_close(seed, mismatch):
    """f(z) = A z: every quotient <= ||A||_2; with labels off by up to ``mismatch`` (and that
    stated), still <= ||A||_2; with exact labels the largest comes within 2% of ||A||_2."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(2, 3))
    z = rng.uniform(-1, 1, (3000, 3))
    noise = rng.normal(size=(len(z), 2))
    noise *= mismatch * rng.uniform(0, 1, (len(z), 1)) / np.linalg.norm(noise, axis=1, keepdims=True)
    norm = np.linalg.norm(a, 2)
    assert difference_quotients(z, z @ a.T + noise, mismatch).lower.max(initial=0.0) <= norm
    assert difference_quotients(z, z @ a.T).lower.max() >= 0.98 * norm


def _data_only(**stated) -> coils.System:
    return coils.System(name="decay, data only", formula="unknown", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                        torch_f=lambda x, u: -x, **stated)


def test_a_stated_lipschitz_bound_below_the_datas_fails_both_checks(decay, decay_data):
    """f = -x has L_f = 1; a user states 0.5. Without this check theorem2 at r = 0.9 passed under
    that assumption (and local_data used it); now both fail and say by how much."""
    _, model, spec = decay
    data = decay_data["dense"](40)
    wrong = _data_only(lipschitz_bound=0.5)
    local = local_data_check(model, spec, wrong, data, LOCAL)
    theorem2 = theorem2_check(spec, wrong, data, 0.9, CLOSED_FORM_SETTINGS)
    for check in (local, theorem2):
        assert check.status == "fail", check.summary
        assert "the stated L_f = 0.5 is below 0.99" in check.summary and "rows " in check.summary
        assert 0.99 <= check.terms["L_f_data_lower"].value <= 1.0
    right = local_data_check(model, spec, _data_only(lipschitz_bound=1.0), data, LOCAL)
    assert right.status != "fail" and right.terms["L_f_data_lower"].value <= 1.0


def test_a_stated_per_box_bound_below_the_datas_fails(decay, decay_data):
    _, model, spec = decay
    data = decay_data["dense"](40)
    small_near_origin = lambda lo, hi: np.where(np.abs(lo).max(axis=1) < 0.2, 0.3, 1.0)
    check = local_data_check(model, spec, _data_only(lipschitz_bound=1.0, local_lipschitz=small_near_origin), data,
                             replace(LOCAL, local_max_cells=5000))
    assert check.status == "fail" and "the stated per-box bound 0.3 on the smallest box holding rows" in check.summary


def test_labels_checked_against_a_formula_give_a_lower_bound_of_the_computed_one(decay, decay_data):
    """With f's formula, L_f is computed (an upper bound) and the data's lower bound sits below it."""
    system, model, spec = decay
    check = local_data_check(model, spec, system, decay_data["dense"](40), LOCAL)
    assert check.terms["L_f_data_lower"].value <= check.terms["L_f"].value
    assert check.terms["L_f_data_lower"].value >= 0.99


def test_samples_outside_x_or_u_are_not_compared():
    """Two samples outside X x U (where no stated bound applies) with a steep difference: ignored."""
    from verify.bounds._quotients import stated_bounds_check
    from verify.certificate import Term

    system = _data_only(lipschitz_bound=1.0)
    x = np.array([[0.1, 0.1], [0.1, 0.11], [2.0, 2.0], [2.0, 2.001]])
    data = Dataset(x, np.zeros((4, 1)), np.array([[-0.1, -0.1], [-0.1, -0.11], [0.0, 0.0], [5.0, 5.0]]))
    term, why = stated_bounds_check(system, Term(1.0, "assumption", "stated"), data.x, data.u, data.xdot, 0.0, True)
    assert why is None and term.value <= 1.0
