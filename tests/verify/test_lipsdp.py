"""Tests of the certified LipSDP bound and the spectral-product baseline."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from verify.bounds._lipsdp import lipsdp_bound, spectral_product_bound
from verify.arithmetic._network import MLPSpec


def _net(rng, sizes, activation="tanh", scale=1.0):
    weights = tuple(scale * rng.normal(size=(o, i)) / np.sqrt(i) for i, o in zip(sizes[:-1], sizes[1:]))
    biases = tuple(rng.normal(size=sizes[i + 1]) for i in range(len(sizes) - 1))
    return MLPSpec(weights, biases, activation)


def _sampled_max_norm(spec, rng, count=4000, radius=4.0):
    x = rng.uniform(-radius, radius, (count, spec.input_dim))
    return float(np.max(np.linalg.norm(spec.jacobian(x), 2, axis=(1, 2))))


def test_single_linear_layer_gives_its_spectral_norm():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(3, 5))
    spec = MLPSpec((w,), (np.zeros(3),), "tanh")
    res = lipsdp_bound(spec)
    exact = np.linalg.norm(w, 2)
    assert res.status == "certified" and res.kind == "upper_bound"
    assert exact <= res.value <= exact * (1 + 1e-6)
    assert spectral_product_bound(spec).value == pytest.approx(exact, rel=1e-6)


@settings(max_examples=25, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.lists(st.integers(2, 8), min_size=1, max_size=3),
    st.sampled_from(["tanh", "smooth_relu"]),
    st.sampled_from(["neuron", "layer"]),
)
def test_certified_bound_is_sound_and_tight(seed, hidden, activation, form):
    rng = np.random.default_rng(seed)
    spec = _net(rng, [int(rng.integers(1, 4))] + hidden + [int(rng.integers(1, 3))], activation)
    res = lipsdp_bound(spec, form=form)
    assert res.status == "certified", res.message
    assert res.value >= _sampled_max_norm(spec, rng)
    assert res.value <= spectral_product_bound(spec).value * (1 + 1e-6)
    assert res.value == pytest.approx(res.solver_value, rel=1e-3)
    assert res.value >= res.solver_value * (1 - 1e-6)


def test_neuron_form_is_at_least_as_tight_as_layer_form():
    rng = np.random.default_rng(5)
    spec = _net(rng, [2, 6, 6, 1])
    assert lipsdp_bound(spec, form="neuron").value <= lipsdp_bound(spec, form="layer").value * (1 + 1e-6)


@pytest.mark.parametrize("solver", ["NO_SUCH_SOLVER", lambda problem: None, lambda problem: 1 / 0])
def test_solver_failure_is_inconclusive(solver):
    spec = _net(np.random.default_rng(1), [2, 4, 1])
    res = lipsdp_bound(spec, solver=solver)
    assert res.status == "inconclusive" and res.value is None and res.message


def test_bad_form_raises():
    with pytest.raises(ValueError):
        lipsdp_bound(_net(np.random.default_rng(1), [2, 3, 1]), form="network")


def test_spectral_product_bounds_the_product_of_norms():
    rng = np.random.default_rng(2)
    spec = _net(rng, [3, 7, 5, 2], scale=3.0)
    res = spectral_product_bound(spec)
    exact = np.prod([np.linalg.norm(w, 2) for w in spec.weights])
    assert exact <= res.value <= exact * (1 + 1e-6)
    assert all(n >= np.linalg.norm(w, 2) for n, w in zip(res.layer_norms, spec.weights))


@pytest.mark.slow
@pytest.mark.parametrize("sizes", [(2, 50, 50, 1), (3, 100, 100, 2)])
def test_paper_sized_networks_are_certified_with_cvxopt(sizes):
    rng = np.random.default_rng(0)
    spec = _net(rng, list(sizes))
    res = lipsdp_bound(spec)
    assert res.status == "certified" and res.solver == "CVXOPT"
    assert res.value == pytest.approx(res.solver_value, rel=1e-4)
    assert res.value >= _sampled_max_norm(spec, rng)
