"""Closed-loop metrics after training (coils/closed_loop.py) on closed-form cases.

With every network weight zero, V = eps_pd ||x||^2 (gradV = x for eps_pd = 0.5), u* = 0 and
f_hat = 0, so the projection is active wherever x != 0 and, with alpha = 2, f* = -x wherever
||x||^2 >= eps_proj. On xdot = -a x the closed-loop residual is |1 - a| ||x|| there and the
true Vdot = -a ||x||^2.
"""
from __future__ import annotations

import math

import numpy as np

import pytest

from coils.closed_loop import closed_loop_metrics, closed_loop_summary, regular_grid
from tests.verify.grid_fixtures import linear_system, zero_model


def test_a_model_that_is_exact_on_its_closed_loop():
    metrics = closed_loop_metrics(zero_model(linear_system(1.0)))
    assert metrics["projection_active_fraction"] == 1.0  # 200 x 200 grid: the origin is not a grid point
    assert metrics["true_vdot_nonneg_fraction"] == 0.0
    assert metrics["residual"]["p99"] == pytest.approx(0.0, abs=1e-12)
    # only inside ||x||^2 < eps_proj is f* = -x ||x||^2 / eps_proj short of -x
    assert 0 < metrics["residual"]["max"] < math.sqrt(1e-3)


def test_an_unstable_system_shows_its_error_and_its_growth():
    metrics = closed_loop_metrics(zero_model(linear_system(-1.0)))  # xdot = +x, f* = -x
    assert metrics["residual"]["max"] == pytest.approx(2 * math.sqrt(2), rel=1e-12)  # at the corners
    assert metrics["true_vdot_nonneg_fraction"] == 1.0
    assert metrics["excluded_radius"] == pytest.approx(0.05)
    line = closed_loop_summary(metrics)
    assert "max 2.828" in line and "100.00% outside" in line


def test_regular_grid_covers_the_corners_of_x():
    points, axes = regular_grid(linear_system(1.0, half=2.0), 5)
    assert points.shape == (25, 2) and points.min() == -2.0 and points.max() == 2.0
    assert list(axes[0]) == [-2.0, -1.0, 0.0, 1.0, 2.0]


def test_the_linearizations_at_the_origin_of_a_stabilised_saddle():
    """The saddle ``xdot = A x + e_2 u``, ``A = [[-1, 0.5], [-0.5, 1]]`` (eigenvalues +-sqrt(0.75)),
    with the hand-set ``u* = -3 tanh(tanh(tanh(x_2)))``: K = (0, -3), so ``A + B K = [[-1, 0.5],
    [-0.5, -2]]`` has the double eigenvalue -1.5. The zero model's f_hat is 0 (abscissa 0), and
    the data's local linear model recovers A and B from exact samples."""
    import coils
    from coils.closed_loop import linearization, linearization_summary, local_linear_model
    from tests.verify.grid_fixtures import saddle_system, stabilising_model

    system = saddle_system()
    data = coils.sample_dataset(system, 2000, 0)
    a, b, c, k = local_linear_model(data, system, np.zeros(1))
    assert k == 40 and np.allclose(a, [[-1, 0.5], [-0.5, 1]], atol=1e-9) and np.allclose(b, [[0], [1]], atol=1e-9)
    stabilised = linearization(stabilising_model(system), data)
    assert stabilised["true"] == pytest.approx(-1.5, abs=1e-6) and stabilised["data"] == pytest.approx(-1.5, abs=1e-6)
    assert stabilised["learned"] == 0.0 and stabilised["decides"] == "true" and stabilised["hurwitz"] is True
    open_loop = linearization(zero_model(system))  # u* = 0: the saddle itself
    assert open_loop["true"] == pytest.approx(math.sqrt(0.75), rel=1e-9) and open_loop["hurwitz"] is False
    assert open_loop["data"] is None
    line = linearization_summary(stabilised)
    assert "true closed loop -1.5" in line and "(40 samples nearest the origin) -1.5" in line


def test_without_f_the_data_decide():
    import coils
    from coils.closed_loop import linearization

    known = linear_system(-1.0)  # xdot = +x
    data = coils.sample_dataset(known, 500, 0)
    unknown = coils.System(name="unknown", formula="", u_lim=(1.0,), x_lb=known.x_lb, x_ub=known.x_ub)
    lin = linearization(zero_model(unknown), data)
    assert lin["true"] is None and lin["decides"] == "data" and lin["hurwitz"] is False
    assert lin["data"] == pytest.approx(1.0, abs=1e-9)


def test_the_bang_bang_controller_has_no_linearization():
    import coils
    from coils.closed_loop import linearization, linearization_summary
    from tests.verify.grid_fixtures import TINY

    lin = linearization(coils.CoILSModel(linear_system(-1.0), coils.ModelConfig(variant="control_affine", **TINY)))
    assert lin["hurwitz"] is None and lin["true"] is None
    assert "bang-bang" in linearization_summary(lin)


def test_undetermined_fits_and_jacobians_are_none_not_a_verdict():
    """Samples that do not determine (A, B) (one input value: B unidentifiable), and a true f
    that leaves autograd (its output detached from x): no number, so nothing decides."""
    import coils
    import torch
    from coils.closed_loop import linearization, local_linear_model
    from tests.verify.grid_fixtures import saddle_system, stabilising_model

    system = saddle_system()
    data = coils.sample_dataset(system, 500, 0)
    constant = coils.Dataset(data.x, np.zeros_like(data.u), data.xdot - data.u @ np.array([[0.0, 1.0]]))
    assert local_linear_model(constant, system, np.zeros(1)) is None
    detached = coils.System(name="detached", formula="", u_lim=system.u_lim, x_lb=system.x_lb, x_ub=system.x_ub,
                            torch_f=lambda x, u: torch.as_tensor(system.f(x, u).detach().numpy()))
    lin = linearization(stabilising_model(detached), data)
    assert lin["true"] is None and lin["decides"] == "data" and lin["data"] == pytest.approx(-1.5, abs=1e-6)
