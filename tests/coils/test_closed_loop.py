"""Closed-loop metrics after training (coils/closed_loop.py) on closed-form cases.

With every network weight zero, V = eps_pd ||x||^2 (gradV = x for eps_pd = 0.5), u* = 0 and
f_hat = 0, so the projection is active wherever x != 0 and, with alpha = 2, f* = -x wherever
||x||^2 >= eps_proj. On xdot = -a x the closed-loop residual is |1 - a| ||x|| there and the
true Vdot = -a ||x||^2.
"""
from __future__ import annotations

import math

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
