"""Measurement noise as a named assumption: a system's stated ``label_noise``.

Labels ``xdot_i = f(y_i, v_i) + n_i`` with ``||n_i||`` up to the stated bound (one float, or one per
sample) enter the data checks as each sample's error bound: the certified set is then true for
the noiseless f (checked by dense sampling and simulation), the assumption is named in the
summary, and labels whose noise would fake a decrease near a repelling core prove nothing there.
"""
from __future__ import annotations

from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest
import torch

import coils
from coils.data import Dataset, labels_beyond_rounding, stated_label_noise
from coils.errors import InputError
from coils.simulate import rollout, true_closed_loop
from conftest import grid_data
from verify._settings import VerifySettings
from verify.bounds._data_decrease import DataDecreaseBound
from verify.bounds._data_terms import label_check
from verify.bounds._quotients import difference_quotients
from verify.checks._grid import region_mask, true_decrease_samples
from verify.certificate._certificate import system_record
from verify.checks._local_data import local_data_check

LOCAL = VerifySettings(local_initial=16, local_max_cells=6000, max_boxes=800, excluded_fraction=0.2)


def _unit(rng, shape) -> np.ndarray:
    direction = rng.normal(size=shape)
    return direction / np.linalg.norm(direction, axis=1, keepdims=True)


def _data_only(f, **stated) -> coils.System:
    return coils.System(name="data only", formula="unknown", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                        torch_f=f, **stated)


def _noise_bound(x, u):
    """A per-sample bound: 0.004 at the origin, 0.012 at the corners."""
    return 0.004 * (1.0 + np.sum(x**2, axis=1))


def _survives_sampling_and_simulation(model, system, check) -> None:
    """The certified set of a passed check is not refuted by the noiseless f: the true Vdot < 0 at
    dense points in it outside the excluded ball, and simulated trajectories stay in it."""
    level, radius = check.terms["level"].value, check.terms["excluded_radius"].value
    points, inside = region_mask(model, system, level, 151)
    outside = np.linalg.norm(points, axis=1) > radius
    _, vdot = true_decrease_samples(model, system, points[inside & outside])
    assert (vdot < 0).all()
    starts = points[inside][np.random.default_rng(0).choice(int(inside.sum()), 16, replace=False)]
    paths = rollout(true_closed_loop(system, model), starts, 5.0, dt=0.05, bound=system.escape_box())
    with torch.no_grad():
        peak = np.max([model.V(torch.as_tensor(x)).numpy() for x in paths.x], axis=0)
    assert not paths.escaped.any() and (peak <= level * (1 + 1e-9)).all()


@pytest.mark.parametrize("stated", [0.01, _noise_bound], ids=["global", "per sample"])
def test_labels_noisy_up_to_the_stated_bound_certify_a_true_set_and_name_the_assumption(decay, stated):
    """f = -x measured with noise of norm exactly the stated bound in random directions: the
    check passes under assumptions that name label_noise, on a set that the noiseless f does not
    refute."""
    _, model, spec = decay
    exact = grid_data(_data_only(lambda x, u: -x), 100)
    bound = np.full(len(exact.x), stated) if isinstance(stated, float) else stated(exact.x, exact.u)
    noisy = Dataset(exact.x, exact.u, exact.xdot + bound[:, None] * _unit(np.random.default_rng(0), exact.x.shape))
    system = _data_only(lambda x, u: -x, lipschitz_bound=1.0, label_noise=stated)
    check = local_data_check(model, spec, system, noisy, LOCAL)
    assert check.status == "pass_under_assumptions", check.summary
    assert "label_noise" in check.summary and check.terms["label_mismatch"].kind == "assumption"
    assert check.terms["label_mismatch"].value == pytest.approx(bound.max())
    _survives_sampling_and_simulation(model, system, check)


def _repelling_core(x, u):
    """xdot = -x (||x||^2 - 0.09): decay outside ||x|| = 0.3, away from the origin inside it."""
    return -x * ((x**2).sum(-1, keepdim=True) - 0.09) + 0 * u


def _core_system(**stated) -> coils.System:
    """The repelling core on X = [-0.5, 0.5]^2, where its Jacobian norm is at most 1.41."""
    return coils.System(name="core, data only", formula="unknown", x_lb=(-0.5, -0.5), x_ub=(0.5, 0.5), u_lim=(1.0,),
                        torch_f=_repelling_core, **stated)


def test_noise_that_fakes_a_decrease_inside_a_repelling_core_proves_nothing_there(decay):
    """Labels shifted by 0.05 toward the origin show decay everywhere, though inside ||x|| = 0.3 the
    true f points outward (by at most 0.0104), so no ball inside the core is reached. With the
    noise stated, no cell between the radii 0.1 and 0.25 is proven (without adding it, most would
    be) and the check certifies no region for its balls, all inside the core; taken as exact
    labels, the data contradict the stated L_f = 1.5 (samples either side of the origin differ by
    0.1), and the check fails, naming both numbers; where torch_f is there to ask, the labels
    already differ from it."""
    _, model, spec = decay
    exact = grid_data(_core_system(), 60)
    noisy = Dataset(exact.x, exact.u, exact.xdot - 0.05 * exact.x / np.linalg.norm(exact.x, axis=1, keepdims=True))
    points = np.hstack([noisy.x, noisy.u])
    centres = np.random.default_rng(0).uniform(-0.25, 0.25, (600, 2))
    centres = centres[(np.linalg.norm(centres, axis=1) > 0.1) & (np.linalg.norm(centres, axis=1) < 0.25)]
    proven = [(DataDecreaseBound(spec, _core_system(lipschitz_bound=1.5), points, noisy.xdot, 1.5, 4, noise)
               (centres - 0.005, centres + 0.005)[1].hi[:, 0] < 0).mean() for noise in (0.0, 0.05)]
    assert proven[0] > 0.5 and proven[1] == 0.0
    settings = replace(LOCAL, excluded_fraction=0.1, local_radius_factors=(1.0, 2.0, 4.0))  # radii 0.05 to 0.2
    stated = local_data_check(model, spec, _core_system(lipschitz_bound=1.5, label_noise=0.05), noisy, settings)
    assert stated.status == "inconclusive" and stated.terms["level"].value is None, stated.summary
    unstated = local_data_check(model, spec, replace(_core_system(lipschitz_bound=1.5), torch_f=None), noisy, settings)
    assert unstated.status == "fail" and "a lower bound of L_f that the data prove" in unstated.summary
    asked = local_data_check(model, spec, _core_system(lipschitz_bound=1.5), noisy, settings)  # torch_f refutes them
    assert asked.status == "fail" and "differ from the system's torch_f" in asked.summary, asked.summary


def test_a_formula_system_accepts_labels_within_the_stated_noise_and_uses_what_it_finds():
    """Van der Pol's labels with noise of norm 1e-3: beyond rounding, so refused without a stated
    bound; within a stated 1e-3, accepted, and the mismatch used is the one found (an upper bound
    of the true noise, at most the stated bound plus rounding), not an assumption."""
    system = coils.get_system("vanderpol")
    rng = np.random.default_rng(3)
    x = rng.uniform(system.x_lb, system.x_ub, (500, 2))
    u = rng.uniform(-1, 1, (500, 1)) * np.asarray(system.u_lim)
    data = coils.data.label(system, x, u, "test")
    noise = 1e-3 * _unit(rng, x.shape)
    refused = label_check(system, data.x, data.u, data.xdot + noise)
    assert not refused.consistent
    accepted = label_check(replace(system, label_noise=1e-3), data.x, data.u, data.xdot + noise)
    assert accepted.consistent and not accepted.assumed and accepted.term.kind == "upper_bound"
    assert 1e-3 * (1 - 1e-9) <= accepted.mismatch.min() <= 1e-3 * (1 + 1e-9)
    beyond = label_check(replace(system, label_noise=5e-4), data.x, data.u, data.xdot + noise)
    assert not beyond.consistent


def test_per_sample_noise_bounds_enter_the_quotients_pair_by_pair():
    """f(z) = 2 z on a line, samples 0.1 apart: a pair with noise bounds 0.01 and 0.05 loses 0.06
    of its label gap (0.2), not twice the largest bound."""
    z = np.array([[0.0], [0.1]])
    quotients = difference_quotients(z, 2.0 * z, np.array([0.01, 0.05]))
    assert quotients.lower[0] == pytest.approx((0.2 - 0.06) / 0.1)
    assert quotients.lower[0] <= (0.2 - 0.06) / 0.1


@pytest.mark.parametrize("noise", [-0.1, float("nan"), float("inf"), "0.1", True, 2**1024])
def test_a_label_noise_that_is_not_a_bound_is_refused(noise):
    with pytest.raises(InputError, match="label_noise"):
        _data_only(lambda x, u: -x, label_noise=noise)


@pytest.mark.parametrize("bad", [lambda x, u: np.full(len(x), -1.0), lambda x, u: np.zeros(3),
                                 lambda x, u: np.full(len(x), np.nan), lambda x, u: np.full(len(x), np.longdouble(1e308) * 10),
                                 lambda x, u: np.full(len(x), True), lambda x, u: np.full(len(x), 0.1 + 0j),
                                 lambda x, u: np.array([Fraction(1, 10)] * len(x)), lambda x, u: ["0.1"] * len(x)],
                         ids=["negative", "shape", "nan", "overflow", "bool", "complex", "fraction", "strings"])
def test_a_label_noise_function_must_give_one_finite_real_bound_per_sample(bad):
    x, u = np.zeros((4, 2)), np.zeros((4, 1))
    with pytest.raises(InputError, match="label_noise"):
        label_check(_data_only(lambda x, u: -x, label_noise=bad), x, u, np.zeros((4, 2)))


LONG_TENTH = np.longdouble(3) / 10  # 0.3 in 64 bits of mantissa: between two float64s


@pytest.mark.parametrize("stated, exact", [
    (2**53 + 1, Fraction(2**53 + 1)),
    (lambda x, u: np.full(len(x), LONG_TENTH), Fraction(*LONG_TENTH.as_integer_ratio())),
    (lambda x, u: torch.full((len(x),), 0.1, requires_grad=True), Fraction(float(np.float32(0.1))))],
    ids=["large int", "long double", "float32 tensor"])
def test_a_stated_bound_is_never_read_below_its_value(stated, exact):
    """A conversion to float64 that rounds down is moved up one float: the bound used is never
    below the one stated, and at most one float above it (a float32 tensor widens exactly)."""
    x, u = np.zeros((3, 2)), np.zeros((3, 1))
    for value in stated_label_noise(_data_only(lambda x, u: -x, label_noise=stated), x, u):
        assert Fraction(float(value)) >= exact > Fraction(float(np.nextafter(value, -np.inf)))


def test_the_stated_noise_is_recorded_and_coils_train_accepts_labels_within_it():
    """The certificate's system record carries a stated label_noise, and coils-train's label
    warning allows it as the verifier does."""
    system = coils.get_system("vanderpol")
    rng = np.random.default_rng(3)
    x = rng.uniform(system.x_lb, system.x_ub, (200, 2))
    data = coils.data.label(system, x, np.zeros((200, 1)), "test")
    noisy = Dataset(data.x, data.u, data.xdot + 1e-3 * _unit(rng, x.shape))
    assert labels_beyond_rounding(noisy, system) is not None
    assert labels_beyond_rounding(noisy, replace(system, label_noise=1e-3)) is None
    assert "beyond its stated label_noise" in labels_beyond_rounding(noisy, replace(system, label_noise=5e-4))
    assert system_record(replace(system, label_noise=1e-3))["stated_label_noise"] == 1e-3
    assert "stated_label_noise" not in system_record(system)
