"""A system known only through its data: X, U, stated bounds and measurements, no simulator.

Such a system has no f to evaluate (``System.f`` refuses in one line), trains on its data, and is
verified from the data alone: ``local_data`` passes under the named assumptions on the closed form
(f = -x, known to the test only), the checks that need f's formula are inconclusive without a
sampled estimate, and the training metrics that need the true f are left out.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import coils
from coils.closed_loop import closed_loop_metrics
from coils.errors import InputError
from conftest import dense_decay_data
from verify.checks._grid import grid_check
from verify.checks._local_data import local_data_check
from verify._settings import VerifySettings

LOCAL = VerifySettings(local_initial=16, local_max_cells=6000, max_boxes=800, excluded_fraction=0.2)


def _measured_only(**stated) -> coils.System:
    return coils.System(name="measured", formula="unknown", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,), **stated)


def test_a_system_without_f_says_so_when_f_is_asked_for():
    system = _measured_only()
    assert not system.simulates
    with pytest.raises(InputError, match="known only through its data"):
        system.f(torch.zeros(1, 2), torch.zeros(1, 1))
    with pytest.raises(InputError, match="at most one of rhs or torch_f"):
        coils.System(name="both", formula="-x", x_lb=(-1,), x_ub=(1,), u_lim=(1.0,), rhs=lambda x, u, m, p: [-x[0]],
                     torch_f=lambda x, u: -x)


def test_data_alone_certify_a_region_under_the_stated_bound(decay):
    """The closed form's data with L_f = 1 stated: the same pass under assumptions as a system
    given by a torch function, naming the bound and the labels taken as exact."""
    _, model, spec = decay
    check = local_data_check(model, spec, _measured_only(lipschitz_bound=1.0), dense_decay_data(100), LOCAL)
    assert check.status == "pass_under_assumptions", check.summary
    assert "lipschitz_bound" in check.summary and "the labels exact values of f" in check.summary
    assert check.terms["certified_area_fraction_lower"].value > 0.5


def test_checks_that_need_f_are_inconclusive_and_sample_nothing(decay):
    _, model, spec = decay
    check = grid_check(model, spec, _measured_only(lipschitz_bound=1.0), LOCAL)
    assert check.status == "inconclusive" and check.terms["sampled_level"].value is None
    assert "nothing is sampled" in check.summary


def test_training_metrics_that_need_the_true_f_are_left_out(decay):
    _, model, _ = decay
    model.system = _measured_only()
    metrics = closed_loop_metrics(model)
    assert metrics["residual"] is None and metrics["true_vdot_nonneg_fraction"] is None
    assert 0 <= metrics["projection_active_fraction"] <= 1
    assert np.isfinite(metrics["excluded_radius"])
