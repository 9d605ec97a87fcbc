"""The LQR of the data's local linear model (coils/lqr.py) and the terms training takes from it
(coils/train.py: LocalTerms, linear_margin, lqr_imitation), on closed-form linear systems."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import scipy.linalg
import torch

import coils
from coils.closed_loop import _jacobian_at_origin
from coils.lqr import LQR_INPUT_SHARE, local_lqr
from coils.train import LocalTerms, closed_loop_gain, linear_margin, lqr_imitation
from tests.verify.grid_fixtures import saddle_system, stabilising_model, zero_model

SADDLE_A = np.array([[-1.0, 0.5], [-0.5, 1.0]])
SADDLE_B = np.array([[0.0], [1.0]])


def _weights(system):
    half = np.maximum(np.abs(system.x_lb), np.abs(system.x_ub))
    return np.diag(1 / half ** 2), np.diag(1 / (LQR_INPUT_SHARE * np.asarray(system.u_lim)) ** 2)


def test_the_regulator_of_an_exactly_sampled_saddle():
    """Exact samples of a linear system give its (A, B), c = 0, the holding input 0, the LQR of
    the documented weights, and the rate of decrease that the Riccati identity states."""
    system = saddle_system()
    lqr = local_lqr(coils.sample_dataset(system, 2000, 0), system)
    assert np.allclose(lqr.A, SADDLE_A, atol=1e-9) and np.allclose(lqr.B, SADDLE_B, atol=1e-9)
    assert np.allclose(lqr.c, 0, atol=1e-9) and np.allclose(lqr.u_eq, 0, atol=1e-9)
    q, r = _weights(system)
    p = scipy.linalg.solve_continuous_are(SADDLE_A, SADDLE_B, q, r)
    assert np.allclose(lqr.P, p, rtol=1e-6) and np.allclose(lqr.K, -np.linalg.solve(r, SADDLE_B.T @ p), rtol=1e-6)
    closed = lqr.A + lqr.B @ lqr.K
    assert lqr.abscissa == pytest.approx(np.max(np.linalg.eigvals(closed).real)) and lqr.abscissa < 0
    # d/dt x^T P x = -x^T (Q + K^T R K) x along A + B K, and decay is the least ratio to x^T P x
    dissipation = q + lqr.K.T @ r @ lqr.K
    assert np.allclose(closed.T @ lqr.P + lqr.P @ closed, -dissipation, atol=1e-8 * np.abs(dissipation).max())
    x = np.random.default_rng(0).normal(size=(1000, 2))
    ratio = np.einsum("bi,ij,bj->b", x, dissipation, x) / np.einsum("bi,ij,bj->b", x, lqr.P, x)
    assert lqr.decay <= ratio.min() and ratio.min() < lqr.decay * (1 + 1e-3)
    assert lqr.record()["K"] == lqr.K.tolist() and lqr.record()["samples"] == lqr.samples == 40


def test_the_holding_input_of_a_shifted_input():
    """xdot = A x + B (u - 0.75): the holding input is 0.75, found from the fit near u = 0."""
    def rhs(x, u, m, p):
        return [-x[0] + 0.5 * x[1], -0.5 * x[0] + x[1] + u[0] - 0.75]

    system = coils.System(name="shifted", formula="saddle, input shifted", u_lim=(3.0,), rhs=rhs,
                          x_lb=(-1.0, -1.0), x_ub=(1.0, 1.0))
    lqr = local_lqr(coils.sample_dataset(system, 2000, 0), system)
    assert lqr.u_eq == pytest.approx([0.75], abs=1e-9) and lqr.c == pytest.approx([0, -0.75], abs=1e-9)
    terms = LocalTerms.of(lqr, system, torch.float64)
    with torch.no_grad():  # the saturated LQR holds the origin with u_eq
        assert 3.0 * torch.tanh(terms.offset) == pytest.approx(torch.tensor([0.75], dtype=torch.float64))


@pytest.mark.parametrize("shift, found", [(2.6, True), (2.8, False), (3.5, False)])
def test_no_regulator_where_the_holding_input_is_at_the_limit(shift, found):
    """u_lim = 3: a holding input of 2.6 (within 90% of u_lim) gives a regulator; 2.8 and one
    outside U do not (the saturated LQR's offset atanh(u_eq / u_lim) would blow up)."""
    def rhs(x, u, m, p):
        return [-x[0] + 0.5 * x[1], -0.5 * x[0] + x[1] + u[0] - p["shift"]]

    system = coils.System(name="held", formula="saddle, input shifted", u_lim=(3.0,), rhs=rhs,
                          params={"shift": shift}, x_lb=(-1.0, -1.0), x_ub=(1.0, 1.0))
    lqr = local_lqr(coils.sample_dataset(system, 2000, 0), system)
    assert (lqr is not None) is found
    if found:
        assert lqr.u_eq == pytest.approx([shift], abs=1e-9)
        assert torch.isfinite(LocalTerms.of(lqr, system, torch.float64).gain).all()


def test_no_regulator_where_the_input_cannot_reach_an_unstable_mode():
    def rhs(x, u, m, p):
        return [x[0] + 0 * u[0], -x[1]]

    system = coils.System(name="unreachable", formula="xdot = diag(1, -1) x", u_lim=(1.0,), rhs=rhs,
                          x_lb=(-1.0, -1.0), x_ub=(1.0, 1.0))
    assert local_lqr(coils.sample_dataset(system, 2000, 0), system) is None


def test_the_gain_and_the_margin_of_a_hand_set_controller():
    """u* = -3 tanh(tanh(tanh(x_2))) on the saddle: K = (0, -3) by central differences as by
    autograd, and the margin term equals its closed form in the LQR's metric; u* = 0 leaves the
    saddle itself, whose margin is larger."""
    system = saddle_system()
    lqr = local_lqr(coils.sample_dataset(system, 2000, 0), system)
    terms = LocalTerms.of(lqr, system, torch.float64)
    stabilised = copy.deepcopy(stabilising_model(system)).double()
    gain = closed_loop_gain(stabilised, terms.step).detach().numpy()
    assert np.allclose(gain, _jacobian_at_origin(stabilised.u_star, 2), atol=1e-5)
    assert np.allclose(gain, [[0.0, -3.0]], atol=1e-5)

    def closed_form(k):
        closed = lqr.A + lqr.B @ k
        inverse = np.linalg.inv(np.linalg.cholesky(lqr.P))
        largest = np.linalg.eigvalsh(inverse @ (closed.T @ lqr.P + lqr.P @ closed) @ inverse.T)[-1]
        return max(largest + 0.5 * lqr.decay, 0.0) ** 2

    assert float(linear_margin(stabilised, terms).detach()) == pytest.approx(closed_form(gain), rel=1e-6, abs=1e-12)
    open_loop = float(linear_margin(zero_model(system).double(), terms).detach())
    assert open_loop == pytest.approx(closed_form(np.zeros((1, 2))), rel=1e-9) and open_loop > 0
    assert float(linear_margin(stabilised, terms).detach()) < open_loop


def test_the_imitation_term_vanishes_on_the_saturated_lqr_only():
    system = saddle_system()
    lqr = local_lqr(coils.sample_dataset(system, 2000, 0), system)
    terms = LocalTerms.of(lqr, system, torch.float64)
    x = torch.as_tensor(np.random.default_rng(1).uniform(-1, 1, size=(500, 2)))
    u_lim = torch.tensor([3.0], dtype=torch.float64)
    lqr_input = 3.0 * torch.tanh(torch.as_tensor(lqr.K) @ x.T / 3.0).T  # u_eq = 0 here
    assert float(lqr_imitation(terms, x, lqr_input, u_lim)) == pytest.approx(0.0, abs=1e-20)
    assert float(lqr_imitation(terms, x, lqr_input + 0.3, u_lim)) == pytest.approx(0.01, rel=1e-12)


def test_the_local_decrease_term_is_its_closed_form_on_the_saddle():
    """With every weight zero, V = ||x||^2 / 2 and u* = 0, so along the saddle's local linear
    model Vdot = x^T A x = x_2^2 - x_1^2: the term is the mean squared relative shortfall
    ``relu(x_2^2 - x_1^2 + decay V) / V``, at states drawn around the excluded ball."""
    from coils.config import LOCAL_INNER_RADIUS
    from coils.train import local_decrease, local_states

    system = saddle_system()
    lqr = local_lqr(coils.sample_dataset(system, 2000, 0), system)
    terms = LocalTerms.of(lqr, system, torch.float64)
    x = local_states(system, 4000, torch.Generator().manual_seed(0), torch.float64, 0.3)
    radii = x.norm(dim=-1)  # X = [-1, 1]^2: half-widths 1
    assert LOCAL_INNER_RADIUS <= radii.min() and radii.max() <= 0.3
    value = 0.5 * (x ** 2).sum(-1)
    expected = (torch.relu(x[:, 1] ** 2 - x[:, 0] ** 2 + terms.decay * value) / value).pow(2).mean()
    term = local_decrease(zero_model(system).double(), terms, x).detach()
    assert float(term) == pytest.approx(float(expected), rel=1e-9) and float(term) > 0
    # the hand-set controller u* = -3 tanh(tanh(tanh(x_2))) makes Vdot <= -x_1^2 - 1.7 x_2^2 there (|x_2| <= 0.3)
    assert float(local_decrease(stabilising_model(system).double(), terms, x).detach()) == 0.0


def test_the_attack_moves_the_local_states_up_their_shortfall_and_keeps_them_in_the_shells():
    """With every weight zero (V = ||x||^2 / 2, u* = 0) the relative shortfall along the saddle's
    local linear model is ``2 (x_2^2 - x_1^2) / ||x||^2 + decay``, largest on the x_2 axis: the
    attacked states turn towards it (signed steps may overshoot the axis by a step, so nearly
    every state's shortfall rises, and on average by much),
    their radii stay in the shells, the model's parameters get no gradient, and the term of
    :func:`local_decrease` grows."""
    from coils.config import LOCAL_INNER_RADIUS
    from coils.train import attacked_states, local_decrease, local_states

    system = saddle_system()
    lqr = local_lqr(coils.sample_dataset(system, 2000, 0), system)
    terms = LocalTerms.of(lqr, system, torch.float64)
    model = zero_model(system).double()
    fresh = local_states(system, 2000, torch.Generator().manual_seed(1), torch.float64, 0.6)
    moved = attacked_states(model, terms, fresh, 5, 0.6)

    def shortfall(x):
        return 2 * (x[:, 1] ** 2 - x[:, 0] ** 2) / (x ** 2).sum(-1) + terms.decay

    rose = shortfall(moved) >= shortfall(fresh) - 1e-12
    assert float(rose.double().mean()) > 0.9, float(rose.double().mean())
    assert float(shortfall(moved).mean()) > float(shortfall(fresh).mean()) + 0.3
    radii = moved.norm(dim=-1)
    assert LOCAL_INNER_RADIUS * (1 - 1e-12) <= radii.min() and radii.max() <= 0.6 * (1 + 1e-12)
    assert all(p.grad is None for p in model.parameters()) and not moved.requires_grad
    assert float(local_decrease(model, terms, moved).detach()) > float(local_decrease(model, terms, fresh).detach())


def test_the_attack_keeps_the_states_in_the_shells_of_unequal_half_widths():
    """The cart-pole's X has half-widths (1, 1, 0.5, 1): the attacked states' radii, measured in
    half-widths per axis, stay in ``[LOCAL_INNER_RADIUS, outer]``."""
    from coils.config import LOCAL_INNER_RADIUS
    from coils.train import _half_widths, attacked_states, local_states

    system = coils.get_system("cartpole")
    lqr = local_lqr(coils.sample_dataset(system, 4000, 0), system)
    terms = LocalTerms.of(lqr, system, torch.float64)
    fresh = local_states(system, 3000, torch.Generator().manual_seed(2), torch.float64, 0.6)
    moved = attacked_states(zero_model(system).double(), terms, fresh, 8, 0.6)
    radii = (moved / _half_widths(system, torch.float64)).norm(dim=-1)
    assert LOCAL_INNER_RADIUS * (1 - 1e-12) <= radii.min() and radii.max() <= 0.6 * (1 + 1e-12)
    assert not torch.equal(moved, fresh)
