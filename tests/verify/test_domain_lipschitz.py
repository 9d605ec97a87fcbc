"""Tests of the domain-restricted Lipschitz bound and the generic branch and bound."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from verify.bounds._domain_lipschitz import (
    domain_lipschitz_bound,
    interval_spectral_norm_bound,
    taylor_jacobian_model,
    taylor_jacobian_norm_bound,
)
from verify.arithmetic._centered import CenteredJet
from verify.arithmetic._interval import Interval, mlp_jet
from verify.arithmetic._network import MLPSpec


def _net(rng, sizes, activation="tanh"):
    weights = tuple(rng.normal(size=(sizes[i + 1], sizes[i])) / np.sqrt(sizes[i]) for i in range(len(sizes) - 1))
    biases = tuple(0.3 * rng.normal(size=sizes[i + 1]) for i in range(len(sizes) - 1))
    return MLPSpec(weights, biases, activation)


def _sampled_max(spec, lo, hi, rng, count=5000):
    x = lo + rng.uniform(0, 1, (count, lo.size)) * (hi - lo)
    corners = np.array(np.meshgrid(*zip(lo, hi))).reshape(lo.size, -1).T
    x = np.concatenate([x, corners])
    return float(np.max(np.linalg.norm(spec.jacobian(x), 2, axis=(1, 2))))


def test_linear_network_gives_the_exact_spectral_norm():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(2, 3))
    spec = MLPSpec((w,), (np.zeros(2),), "tanh")
    res = domain_lipschitz_bound(spec, -np.ones(3), np.ones(3))
    exact = np.linalg.norm(w, 2)
    assert res.converged and res.kind == "upper_bound"
    assert exact <= res.upper <= exact * (1 + 1e-9)
    assert res.lower_estimate == pytest.approx(exact, rel=1e-12)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["tanh", "smooth_relu"]), st.integers(1, 3), st.integers(1, 2))
def test_bound_is_above_sampled_norms(seed, activation, n_in, n_out):
    rng = np.random.default_rng(seed)
    spec = _net(rng, [n_in, 6, 5, n_out], activation)
    lo, hi = -rng.uniform(0.2, 2, n_in), rng.uniform(0.2, 2, n_in)
    res = domain_lipschitz_bound(spec, lo, hi, rel_tol=0.05, max_boxes=1000)
    assert res.upper >= _sampled_max(spec, lo, hi, rng)
    assert res.upper >= res.lower_estimate
    if res.converged:
        assert res.upper <= res.lower_estimate * 1.05 + 1e-12


def test_tightness_improves_with_budget():
    rng = np.random.default_rng(4)
    spec = _net(rng, [3, 16, 16, 2])
    lo, hi = np.array([-1.3, -1.3, -5.0]), np.array([1.3, 1.3, 5.0])
    small = domain_lipschitz_bound(spec, lo, hi, max_boxes=64, batch_boxes=16)
    large = domain_lipschitz_bound(spec, lo, hi, max_boxes=1500, batch_boxes=64)
    assert not small.converged
    assert large.upper < small.upper
    assert large.upper >= _sampled_max(spec, lo, hi, rng)



def test_budget_exhaustion_keeps_a_sound_bound():
    rng = np.random.default_rng(2)
    spec = _net(rng, [2, 10, 1])
    lo, hi = -2 * np.ones(2), 2 * np.ones(2)
    res = domain_lipschitz_bound(spec, lo, hi, rel_tol=0.0, max_boxes=10, batch_boxes=4)
    assert not res.converged and res.boxes >= 10
    assert res.upper >= _sampled_max(spec, lo, hi, rng)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 3), st.integers(1, 4), st.floats(0, 1))
def test_interval_norm_bound_covers_every_member(seed, m, n, width):
    rng = np.random.default_rng(seed)
    mid = rng.normal(size=(1, m, n))
    rad = width * rng.uniform(0, 1, (1, m, n))
    bound = interval_spectral_norm_bound(Interval(mid - rad, mid + rad))[0]
    members = mid + rad * rng.uniform(-1, 1, (200, m, n))
    assert bound >= np.max(np.linalg.norm(members, 2, axis=(1, 2)))
    if m * n <= 8:  # exact up to rounding: the maximum is attained at a corner
        signs = np.array(list(itertools.product([-1.0, 1.0], repeat=m * n))).reshape(-1, m, n)
        assert bound <= np.max(np.linalg.norm(mid + rad * signs, 2, axis=(1, 2))) * (1 + 1e-9)


def test_point_matrix_norm_is_exact_up_to_rounding():
    rng = np.random.default_rng(7)
    for shape in [(1, 5), (2, 3), (3, 2), (4, 1), (2, 4)]:
        a = rng.normal(size=(10,) + shape)
        bound = interval_spectral_norm_bound(Interval(a, a))
        exact = np.linalg.norm(a, 2, axis=(1, 2))
        assert np.all(bound >= exact) and np.all(bound <= exact * (1 + 1e-12))


def test_invalid_box_raises():
    spec = _net(np.random.default_rng(0), [2, 3, 1])
    with pytest.raises(ValueError):
        domain_lipschitz_bound(spec, [1.0, 0.0], [0.0, 1.0])


@pytest.mark.slow
def test_paper_sized_dynamics_network_converges():
    rng = np.random.default_rng(0)
    spec = _net(rng, [3, 100, 100, 2])
    lo, hi = np.array([-1.3, -1.3, -5.0]), np.array([1.3, 1.3, 5.0])
    res = domain_lipschitz_bound(spec, lo, hi, rel_tol=0.05, max_seconds=900.0)
    assert res.upper >= _sampled_max(spec, lo, hi, rng)
    assert res.converged


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["tanh", "smooth_relu"]), st.sampled_from([0.05, 0.5, 2.0]))
def test_taylor_model_and_jet_bounds_cover_sampled_norms(seed, activation, width):
    rng = np.random.default_rng(seed)
    spec = _net(rng, [3, 7, 6, 2], activation)
    lo = rng.uniform(-1, 1, (8, 3))
    hi = lo + width * rng.uniform(0.1, 1, (8, 3))
    points = lo[:, None] + rng.uniform(0, 1, (8, 300, 3)) * (hi - lo)[:, None]
    sampled = np.linalg.norm(spec.jacobian(points.reshape(-1, 3)), 2, axis=(1, 2)).reshape(8, 300).max(axis=1)
    assert np.all(taylor_jacobian_norm_bound(spec, lo, hi) >= sampled)
    assert np.all(interval_spectral_norm_bound(mlp_jet(spec, CenteredJet.variables(lo, hi, order=2)).grad) >= sampled)
    pj, qj, rj, offset = taylor_jacobian_model(spec, lo, hi)
    d = points - 0.5 * (lo + hi)[:, None]
    jac = spec.jacobian(points.reshape(-1, 3)).reshape(8, 300, 2, 3)
    model = (pj[:, None] + (qj[:, None] * Interval(d, d)[:, :, None, None, :]).sum(axis=-1) + rj[:, None])
    tol = 1e-12 * (1 + np.abs(jac))
    assert np.all(model.lo <= jac + tol) and np.all(jac - tol <= model.hi)
