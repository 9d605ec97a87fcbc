"""Stated bounds of f's rate of change that the data contradict are refused.

A difference quotient of two samples is a lower bound of every Lipschitz constant of f on a
convex set holding both: never above the true constant of a linear map, and a stated L_f (or a
stated per-box bound) below one fails the checks that would rest on it, naming both numbers.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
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


def test_samples_with_the_same_label_give_a_quotient_of_zero():
    """Distinct samples whose labels are equal (f flat between them, or one input's effect lost in
    rounding): the rounding terms of the labels' distance used to reach below 0 and crash the
    check; the quotient is 0, a lower bound of any L_f."""
    z = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.1 + 1e-9], [1.0, 1.0, 0.0]])
    xdot = np.array([[1e-200, 2.0], [1e-200, 2.0], [3.0, 4.0]])
    quotients = difference_quotients(z, xdot)
    same = (quotients.i == 0) & (quotients.j == 1)
    assert same.sum() == 1 and quotients.lower[same][0] == 0.0
    assert quotients.lower.max() > 0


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
    theorem2 = theorem2_check(model, spec, wrong, data, 0.9, CLOSED_FORM_SETTINGS)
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


def _steep(x, u):
    """-x plus a step of height 4 and slope 40 across x0 = 0.13: L_f is about 39 there, 1 elsewhere."""
    return torch.stack([-x[:, 0] + 2 * torch.tanh(20 * (x[:, 0] - 0.13)), -x[:, 1]], 1)


def test_a_stated_bound_below_torch_fs_own_jacobian_fails_where_the_data_cannot_tell(decay, decay_data):
    """4 x 4 samples, none near the step, prove L_f >= 8 at most; a stated L_f of 10 passes
    them, but torch_f's Jacobian sampled by autograd reaches about 39: refused, globally and per
    box (a per-box bound of 10 near the step), naming both numbers; a true bound is not."""
    _, model, spec = decay
    sparse = decay_data["sparse"]()
    with torch.no_grad():
        data = Dataset(sparse.x, sparse.u, _steep(torch.tensor(sparse.x), torch.tensor(sparse.u)).numpy(), "steep")
    settings = replace(LOCAL, samples=2000)
    steep = lambda **stated: coils.System(name="steep", formula="unknown", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                                         torch_f=_steep, **stated)
    low = local_data_check(model, spec, steep(lipschitz_bound=10.0), data, settings)
    assert low.status == "fail" and "the stated L_f = 10 is below 38.9" in low.summary, low.summary
    assert "largest Jacobian norm of torch_f by autograd" in low.summary
    assert low.terms["L_f_data_lower"].value < 10
    ten_near_step = lambda lo, hi: np.where(np.abs(lo[:, 0] - 0.13) < 0.1, 10.0, 41.0)
    per_box = local_data_check(model, spec, steep(lipschitz_bound=41.0, local_lipschitz=ten_near_step), data, settings)
    assert per_box.status == "fail" and "the stated per-box bound 10 on a box" in per_box.summary, per_box.summary
    assert local_data_check(model, spec, steep(lipschitz_bound=41.0), data, settings).status != "fail"


def test_labels_that_are_not_torch_fs_values_fail(decay, decay_data):
    """A torch-function system whose data are another plant's (f = -x labelled, torch_f = +x with
    a true stated L_f): the labels are compared with torch_f in float64 and refused; within a
    stated label_noise that covers the difference they are accepted (as noise)."""
    _, model, spec = decay
    data = decay_data["dense"](40)
    other = coils.System(name="growth", formula="unknown", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                         torch_f=lambda x, u: x, lipschitz_bound=1.0)
    check = local_data_check(model, spec, other, data, LOCAL)
    assert check.status == "fail" and "differ from the system's torch_f" in check.summary, check.summary
    assert theorem2_check(model, spec, other, data, 0.9, CLOSED_FORM_SETTINGS).status == "fail"
    shifted = Dataset(data.x, data.u, data.xdot + 1e-4, "shifted")
    assert local_data_check(model, spec, _data_only(lipschitz_bound=1.0), shifted, LOCAL).status == "fail"
    noisy = local_data_check(model, spec, _data_only(lipschitz_bound=1.0, label_noise=2e-4), shifted, LOCAL)
    assert noisy.status != "fail", noisy.summary


def test_two_labels_at_one_point_further_apart_than_their_errors_fail():
    """Samples at the same (x, u) whose labels differ by more than their stated errors allow fit
    no f at all: the check fails whatever bound is stated; within the errors they are accepted."""
    from verify.bounds._quotients import stated_bounds_check
    from verify.certificate import Term

    z = np.array([[0.2, 0.2, 0.0], [0.2, 0.2, 0.0], [0.5, 0.5, 0.0]])
    xdot = np.array([[0.0, 0.0], [0.3, 0.0], [-0.5, -0.5]])
    bound = Term(100.0, "assumption", "stated")
    for noise, refused in ((0.1, True), (0.2, False)):
        data_lower, why = stated_bounds_check(_data_only(lipschitz_bound=100.0, label_noise=noise), bound, z[:, :2],
                                              z[:, 2:], xdot, noise, True)
        assert (why is not None and "same (x, u)" in why) == refused, why
        assert np.isfinite(data_lower.value)


def test_labels_a_few_ulps_apart_at_points_one_ulp_apart_refute_no_true_bound():
    """Found by refinement on the bicycle: two samples one ulp apart, labelled by f in float64,
    differ by 8 ulps of 16.9, a 'quotient' of 128 against a true per-box bound of 113. Labels
    taken as f's values keep their rounding in the comparison, so no true bound is refused."""
    from verify.bounds._quotients import stated_bounds_check
    from verify.certificate import Term

    point = np.array([0.2, 0.2, 0.5])
    z = np.array([point, np.nextafter(point, 1.0), [0.6, 0.6, 0.5]])
    xdot = np.array([[-1.6, -16.88106894], [-1.6, -16.88106894 + 8 * np.spacing(16.88)], [-1.2, -16.5]])
    _, why = stated_bounds_check(_data_only(lipschitz_bound=2.0), Term(2.0, "assumption", "stated"), z[:, :2],
                                 z[:, 2:], xdot, 0.0, True)
    assert why is None, why


def _odd(f, **stated) -> coils.System:
    return coils.System(name="odd", formula="unknown", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,), torch_f=f,
                        **{"lipschitz_bound": 10.0, **stated})


def test_a_torch_f_in_float32_is_still_asked_and_one_that_cannot_be_is_an_input_error():
    """Found by review: a torch_f with float32 weights (an error on float64 input) switched both
    refusals off, and another plant's data passed. It is asked in float32 then: its own labels
    pass, another plant's fail, and its Jacobian is sampled. A torch_f that raises whatever it is
    given, or returns no tensor of shape (B, n), is one input error; one that is not finite where
    the labels are is refused; a kinked one is sampled where its Jacobian is finite."""
    import pytest

    from coils.errors import InputError
    from verify.bounds._data_terms import label_check
    from verify.bounds._lipschitz import sampled_jacobian_norm

    x = np.random.default_rng(0).uniform(-1, 1, (50, 2))
    u = np.zeros((50, 1))
    weights = torch.nn.Linear(2, 2)  # float32
    learned = _odd(lambda x, u: weights(x))
    with torch.no_grad():
        own = weights(torch.tensor(x, dtype=torch.float32)).double().numpy()
    check = label_check(learned, x, u, own)
    assert check.consistent and check.assumed and check.mismatch.max() == 0  # asked at float32(x), as labelled
    with torch.no_grad():
        exact = torch.nn.functional.linear(torch.tensor(x), weights.weight.double(), weights.bias.double()).numpy()
    rounded = label_check(learned, x, u, exact)  # the same map in float64: torch_f's float32 rounding apart
    assert rounded.consistent and 0 < rounded.mismatch.max() < 1e-5
    assert not label_check(learned, x, u, own + 1e-3).consistent
    assert np.isfinite(sampled_jacobian_norm(learned, 200, 0).value)
    for f in (lambda x, u: (-x).numpy(), lambda x, u: -x.T, lambda x, u: torch.stack([x[:, 1], u[:, 1]], 1),
              lambda x, u: (_ for _ in ()).throw(AssertionError("float32 only"))):
        with pytest.raises(InputError, match="torch_f"):
            label_check(_odd(f), x, u, -x)
        assert sampled_jacobian_norm(_odd(f), 200, 0).value is None
    nowhere = label_check(_odd(lambda x, u: x * float("nan")), x, u, -x)
    assert not nowhere.consistent and "not finite" in nowhere.refusal
    kinked = lambda x, u: torch.stack([torch.where(x[:, 0] > 0, torch.sqrt(x[:, 0].clamp(min=0)), 0 * x[:, 0]),
                                       -x[:, 1]], 1)
    with torch.no_grad():
        labels = kinked(torch.tensor(x), torch.tensor(u)).numpy()
    assert label_check(_odd(kinked), x, u, labels).consistent
    assert np.isfinite(sampled_jacobian_norm(_odd(kinked), 200, 0).value)


def test_labels_rounded_within_the_label_checks_tolerance_refute_no_true_bound():
    """Found by review: labels written with 7 significant digits pass the label check (within
    1e-6 relative of torch_f), but pairs 1e-6 apart then 'proved' L_f >= 70 for a pendulum whose
    L_f is below 33.22. Each label's distance from torch_f's value is part of its error bound now;
    the same pairs with their labels moved 1e-3 (refused by the label check) still fail."""
    from verify.bounds._data_terms import label_check
    from verify.bounds._quotients import stated_bounds_check
    from verify.certificate import Term

    def pendulum(x, u):
        return torch.stack([x[:, 1], (0.15 * 9.81 * 0.5 * torch.sin(x[:, 0]) + u[:, 0] - 0.1 * x[:, 1]) / 0.0375], 1)

    system = coils.System(name="pendulum", formula="unknown", x_lb=(-4, -4), x_ub=(4, 4), u_lim=(5.0,),
                          torch_f=pendulum, lipschitz_bound=33.22)
    rng = np.random.default_rng(1)
    z = rng.uniform([-3.9, -3.9, -4.9], [3.9, 3.9, 4.9], (500, 3))
    z = np.vstack([z, z + rng.uniform(-1e-6, 1e-6, z.shape)])
    with torch.no_grad():
        exact = pendulum(torch.tensor(z[:, :2]), torch.tensor(z[:, 2:])).numpy()
    rounded = np.vectorize(lambda v: float(f"{v:.7g}"))(exact)
    labels = label_check(system, z[:, :2], z[:, 2:], rounded)
    assert labels.consistent and labels.mismatch.max() > 0
    term, why = stated_bounds_check(system, Term(33.22, "assumption", "stated"), z[:, :2], z[:, 2:], rounded,
                                    labels.mismatch, labels.assumed)
    assert why is None and term.value <= 33.22, why
    without = stated_bounds_check(system, Term(33.22, "assumption", "stated"), z[:, :2], z[:, 2:], rounded,
                                  0.0, True)[1]
    assert without is not None and "a lower bound of L_f that the data prove" in without  # the test has teeth


def test_a_per_box_bound_that_raises_is_an_input_error(decay, decay_data):
    """A stated local_lipschitz that raises is one clear input error, not a traceback."""
    import pytest

    from coils.errors import InputError

    _, model, spec = decay
    broken = lambda lo, hi: 1 / 0
    with pytest.raises(InputError, match="local_lipschitz"):
        local_data_check(model, spec, _data_only(lipschitz_bound=1.0, local_lipschitz=broken), decay_data["dense"](10),
                         LOCAL)


def test_a_torch_f_autograd_cannot_follow_is_refuted_by_its_own_difference_quotients(decay, decay_data):
    """Found by review: a torch_f through numpy (no autograd) switched the Jacobian refutation
    off, and a ripple of slope 1.36 that vanishes at every sample passed under a stated L_f = 1.
    Difference quotients of torch_f's values refute it; the same plant without the ripple is not
    refuted. Labels that are not finite, and values that are not real floats, are refused."""
    import pytest

    from coils.errors import InputError
    from verify.bounds._data_terms import label_check

    _, model, spec = decay
    data = decay_data["dense"](40)  # grid centres -1 + (i + 0.5) / 20: the ripple is 0 at each
    ripple = lambda x: 0.01 * torch.sin(np.pi * (x[:, 0] + 1 - 0.025) / 0.05)
    through_numpy = lambda g: (lambda x, u: torch.from_numpy(g(torch.from_numpy(x.numpy()), u).numpy()))
    rippled = through_numpy(lambda x, u: torch.stack([-x[:, 0], -x[:, 1] + ripple(x)], 1))
    check = local_data_check(model, spec, _odd(rippled, lipschitz_bound=1.0), data, LOCAL)
    assert check.status == "fail" and "by difference quotients of torch_f's values" in check.summary, check.summary
    plain = coils.System(name="plain", formula="unknown", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                         torch_f=through_numpy(lambda x, u: -x), lipschitz_bound=1.0)
    assert local_data_check(model, spec, plain, data, LOCAL).status != "fail"
    x, u = data.x[:20], data.u[:20]
    labels = -x.copy()
    labels[3, 0] = np.inf
    refused = label_check(plain, x, u, labels)
    assert not refused.consistent and "not finite" in refused.refusal
    for f in (lambda x, u: -x + 1j, lambda x, u: (-x).long()):
        with pytest.raises(InputError, match="real floating-point"):
            label_check(_odd(f), x, u, -x)
    bfloat = label_check(_odd(lambda x, u: (-x).bfloat16()), x, u, -x)  # 8 bits: its rounding is beyond 1e-6
    assert not bfloat.consistent and "differ from the system's torch_f" in bfloat.refusal
