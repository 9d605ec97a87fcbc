"""verify/bounds/_data_terms.py: the density delta (upper bound) and the data error e (upper bound).

delta = sup_{x in X} dist((x, u*(x)), D) is checked against a dense sample of X (a lower
estimate of the supremum, so the bound must be above it) and against the case where the data
are the grid itself (the grid part vanishes and only the inflation is left). e is checked
against hand-computed maxima and the float64 errors, which it must bound by at most rounding.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

import coils
from coils.data import Dataset
from verify.bounds._data_terms import cell_centres, data_density, data_error, sample_error_bounds
from verify.bounds._enclosures import controller_bounds, projected_at_points
from verify.arithmetic._extract import model_spec
from verify.bounds._lipschitz import controller_lipschitz
from verify._settings import VerifySettings
from verify.certificate._numbers import canonical


def u_star(model, x):
    with torch.no_grad():
        return model.u_star(torch.as_tensor(x, dtype=torch.float64)).numpy()


@pytest.fixture(scope="module")
def vdp():
    """A tiny untrained vanderpol model (float64), its spec and a sound L_u."""
    torch.manual_seed(5)
    system = coils.get_system("vanderpol")
    model = coils.CoILSModel(system, coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8))).double()
    with torch.no_grad():  # a steep controller, so that the u-part of the distance matters
        model.g_u.linears[0].weight.mul_(4.0)
    spec = model_spec(model)
    lu = controller_lipschitz(spec, system, VerifySettings(max_boxes=2000))
    return system, model, spec, lu.bound.value


def density(system, spec, x, u, lu, cells):
    return data_density(system.x_lb, system.x_ub, system.u_lim, x, u,
                        lambda p: controller_bounds(spec, p), lu, cells)


# --- cell centres -------------------------------------------------------------------------
def test_cell_centres_form_the_regular_grid():
    centres, size = cell_centres(np.array([-1.0, 0.0]), np.array([1.0, 3.0]), 4)
    np.testing.assert_allclose(size, [0.5, 0.75])
    assert centres.shape == (16, 2)
    np.testing.assert_allclose(np.unique(centres[:, 0]), [-0.75, -0.25, 0.25, 0.75])
    np.testing.assert_allclose(np.unique(centres[:, 1]), [0.375, 1.125, 1.875, 2.625])


# --- delta ------------------------------------------------------------------------------------
@pytest.mark.parametrize("cells", [16, 48])
def test_delta_is_the_inflation_when_the_data_are_the_grid(vdp, cells):
    system, model, spec, lu = vdp
    centres, size = cell_centres(np.asarray(system.x_lb), np.asarray(system.x_ub), cells)
    result = density(system, spec, centres, u_star(model, centres), lu, cells)
    half_diagonal = 0.5 * np.sqrt((size**2).sum())
    hand = half_diagonal * np.sqrt(1 + lu**2)
    assert result.inflation == pytest.approx(hand, rel=1e-11)
    assert result.delta.kind == "upper_bound" and result.grid_max.kind == "estimate"
    assert result.grid_max.value <= 1e-12
    assert hand <= result.delta.value <= canonical(hand * (1 + 1e-9), "upper_bound")  # recorded to 6 digits, up
    assert result.n_data_in_domain == cells**2 and result.cells_per_dim == cells


def test_delta_inflation_follows_the_lipschitz_constant(vdp):
    system, model, spec, _ = vdp
    centres, size = cell_centres(np.asarray(system.x_lb), np.asarray(system.x_ub), 16)
    for lu in (0.0, 1.0, 7.5):
        result = density(system, spec, centres, u_star(model, centres), lu, 16)
        assert result.inflation == pytest.approx(0.5 * np.sqrt((size**2).sum()) * np.sqrt(1 + lu**2), rel=1e-11)


@pytest.mark.parametrize("cells", [4, 16, 64])
def test_delta_bounds_the_sampled_supremum_of_the_distance(vdp, cells):
    system, model, spec, lu = vdp
    data = coils.sample_dataset(system, 600, 3)
    result = density(system, spec, data.x, data.u, lu, cells)
    tree = cKDTree(np.hstack([data.x, data.u]))
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(*[np.linspace(a, b, 201) for a, b in zip(system.x_lb, system.x_ub)],
                                indexing="ij"), -1).reshape(-1, 2)
    near = np.asarray(result.worst_state) + rng.uniform(-0.2, 0.2, (5000, 2))
    x = np.vstack([grid, rng.uniform(system.x_lb, system.x_ub, (20000, 2)),
                   np.clip(near, system.x_lb, system.x_ub)])
    distance, _ = tree.query(np.hstack([x, u_star(model, x)]))
    assert distance.max() <= result.delta.value
    # the reported grid part is the distance at the cell centres, recomputed independently
    centres, _ = cell_centres(np.asarray(system.x_lb), np.asarray(system.x_ub), cells)
    at_centres, _ = tree.query(np.hstack([centres, u_star(model, centres)]))
    assert result.grid_max.value == canonical(float(at_centres.max()), "estimate")
    assert result.delta.value == canonical(float(at_centres.max() + result.inflation), "upper_bound")
    assert tuple(result.worst_state) in set(map(tuple, centres))


def test_delta_ignores_data_outside_x_and_u(vdp):
    system, model, spec, lu = vdp
    data = coils.sample_dataset(system, 300, 4)
    base = density(system, spec, data.x, data.u, lu, 16)
    worst = np.asarray(base.worst_state)
    # samples right at the worst state, but with x outside X or u outside U, prove nothing
    outside_x = np.array([[system.x_ub[0] + 1e-3, worst[1]], [worst[0], system.x_lb[1] - 0.5]])
    x = np.vstack([data.x, outside_x, [worst]])
    u = np.vstack([data.u, u_star(model, outside_x), [[system.u_lim[0] * 1.001]]])
    padded = density(system, spec, x, u, lu, 16)
    assert padded.delta.value == base.delta.value
    assert padded.n_data_in_domain == 300


def test_delta_is_infinite_without_data_in_x_and_u(vdp):
    system, model, spec, lu = vdp
    x = np.array([[5.0, 0.0], [0.0, -5.0]])
    result = density(system, spec, x, np.zeros((2, 1)), lu, 8)
    assert result.delta.value == np.inf and result.delta.kind == "upper_bound"
    assert result.n_data_in_domain == 0


def test_delta_of_the_closed_form_grid(decay, decay_data):
    """Zero model (u* = 0), data = 128-grid centres outside ||x||^2 < 1e-3: by hand the worst
    point is the origin, at distance |(3/128, 3/128)| = 0.0331 from the nearest sample."""
    system, model, spec = decay
    data = decay_data["dense"]()
    result = density(system, spec, data.x, data.u, 0.0, 128)
    true_delta = np.hypot(3 / 128, 3 / 128)
    assert result.delta.value >= true_delta
    assert result.delta.value <= canonical(true_delta * (1 + 1e-9), "upper_bound")  # the triangle inequality: tight
    assert result.inflation == pytest.approx(np.hypot(1 / 128, 1 / 128), rel=1e-11)


# --- e ------------------------------------------------------------------------------------------
def f_star64(model, data):
    with torch.no_grad():
        return model.f_star(torch.tensor(data.x), torch.tensor(data.u)).numpy()


def error_of(spec, data):
    return data_error(sample_error_bounds(spec, data.x, data.u, data.xdot), data.x, data.u)


def test_e_is_rounding_small_when_the_data_come_from_f_star(vdp):
    system, model, spec, _ = vdp
    data = coils.sample_dataset(system, 500, 6)
    own = Dataset(data.x, data.u, f_star64(model, data))
    result = error_of(spec, own)
    assert result.e.kind == "upper_bound"
    assert 0.0 < result.e.value <= 1e-9  # the rounding of f*'s evaluation, bounded, not ignored


def test_e_is_the_largest_error_not_a_mean(vdp):
    system, model, spec, _ = vdp
    data = coils.sample_dataset(system, 400, 7)
    result = error_of(spec, data)
    norms = np.linalg.norm(data.xdot - f_star64(model, data), axis=1)
    assert norms.max() <= result.e.value <= canonical(norms.max() + 1e-9, "upper_bound")
    assert result.worst_index == int(np.argmax(norms))
    assert result.e.value > np.sqrt(np.mean(norms**2))  # strictly above the RMS for a spread of errors
    assert result.p99.kind == "estimate" and result.p99.value <= result.e.value


def test_sample_error_bounds_hold_at_every_sample_and_are_tight(vdp):
    """Each bound is at least the float64 error and at most rounding above it; batches do not matter."""
    system, model, spec, _ = vdp
    data = coils.sample_dataset(system, 700, 8)
    norms = np.linalg.norm(data.xdot - f_star64(model, data), axis=1)
    bounds = sample_error_bounds(spec, data.x, data.u, data.xdot)
    assert np.all(bounds >= norms) and np.all(bounds - norms <= 1e-9 * (1 + norms))
    np.testing.assert_array_equal(sample_error_bounds(spec, data.x, data.u, data.xdot, batch=100)[:100], bounds[:100])


@pytest.mark.parametrize("variant", ["general", "control_affine"])
def test_projected_at_points_encloses_f_star(variant):
    """The point enclosure contains the float64 f* (general and bang-bang control-affine u*)."""
    torch.manual_seed(3)
    system = coils.get_system("pendulum")
    config = coils.ModelConfig(variant=variant, hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8))
    model = coils.CoILSModel(system, config).double()
    data = coils.sample_dataset(system, 300, 4)
    f = projected_at_points(model_spec(model), data.x, data.u)
    expected = f_star64(model, data)
    assert np.all(f.lo <= expected) and np.all(expected <= f.hi)
    assert np.max(f.hi - f.lo) <= 1e-9 * (1 + np.abs(expected).max())


def test_e_by_hand_on_a_tiny_dataset(decay):
    """Zero model on xdot = -x: f*(y, v) = -y for ||y||^2 >= eps_proj; xdot = -y + d with
    ||d|| = 0.3, 0.4, 0.5, so e = 0.5 at the third sample."""
    system, model, _ = decay
    x = np.array([[0.5, 0.0], [0.0, -0.6], [0.3, 0.4]])
    u = np.array([[0.2], [-1.0], [0.7]])
    d = np.array([[0.0, 0.3], [0.4, 0.0], [-0.3, -0.4]])
    data = Dataset(x, u, -x + d)
    np.testing.assert_allclose(f_star64(model, data), -x, atol=1e-15)
    result = error_of(model_spec(model), data)
    assert 0.5 <= result.e.value <= canonical(0.5 + 1e-14, "upper_bound")
    assert result.worst_index == 2
    assert result.worst_sample == pytest.approx((0.3, 0.4, 0.7))
    assert result.p99.value == pytest.approx(0.4 + 0.98 * 0.1, abs=1e-12)
