"""Fixtures of the Theorem-2 tests of verify/: tiny models, small budgets, the closed-form case.

The closed-form case (tests/verify/test_theorem2.py, test_cli.py): the user system xdot = -x on
X = [-1, 1]^2 with |u| <= 1, and a CoILS model whose networks g_V, g_u, g_f have every weight
and bias zero, alpha = 2, eps_pd = 0.5. Then exactly V = eps_pd ||x||^2, gradV = x, u* = 0,
f_hat = 0 and, where ||gradV||^2 = ||x||^2 >= eps_proj,
f* = -x ||x||^2 / ||x||^2 = -x, the true f.
"""
from __future__ import annotations

import textwrap

import numpy as np
import pytest
import torch

import coils
from coils.data import Dataset
from verify.bounds._data_terms import cell_centres
from verify.arithmetic._extract import model_spec
from verify._settings import VerifySettings

TINY = dict(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8))

#: small budgets: every branch and bound stays well under a second on a tiny network
SMALL = VerifySettings(density_cells=32, max_boxes=2000, fstar_max_boxes=512, samples=500, r_candidates=4)

#: the closed-form case needs a finer density grid (the delta bound is cell-size limited)
CLOSED_FORM_SETTINGS = VerifySettings(density_cells=128, max_boxes=800, fstar_max_boxes=512, samples=500,
                                      r_candidates=4)

DECAY_SOURCE = """
    from coils import System

    def rhs(x, u, m, p):
        return [-x[0] + 0 * u[0], -x[1]]

    DECAY = System(name="decay", formula="xdot = -x", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,), rhs=rhs)
"""

ALPHA, EPS_PD = 2.0, 0.5

#: A counterexample system for Theorem 2 without its Theorem-1 precondition. With eps_pd = 0.01
#: and zero g_V, gradV = 0.02 x and ||gradV||^2 <= 8e-4 < eps_proj on X = [-1, 1]^2, so the
#: eps_proj floor of eq. (15) is active everywhere. f_hat = 0.1 tanh(tanh(x)) (componentwise), and
#: the TRUE system is the model's own f* (so e ~ 0):
#:     f = f_hat - gradV (gradV . f_hat + alpha V) / eps_proj.
#: Then Vdot = gradV . f = 0.02 (0.1 S - 0.4 ||x||^2 (0.1 S + ||x||^2)), S = sum x_i tanh(tanh(x_i)),
#: and 0.864 ||x||^2 <= S <= ||x||^2 for |x_i| <= 0.5, so Vdot > 0 on 0 < ||x|| < 0.44: no true
#: trajectory from ||x0|| = 0.4 ever enters ||x|| <= 0.35.
RING_SOURCE = """
    from coils import System

    def rhs(x, u, m, p):
        fh = [0.1 * m.tanh(m.tanh(x[0])) + 0 * u[0], 0.1 * m.tanh(m.tanh(x[1]))]
        g = [0.02 * x[0], 0.02 * x[1]]
        violation = g[0] * fh[0] + g[1] * fh[1] + 0.02 * (x[0] * x[0] + x[1] * x[1])
        return [fh[0] - g[0] * violation / 0.001, fh[1] - g[1] * violation / 0.001]

    RING = System(name="ring", formula="f = f_hat - gradV (gradV . f_hat + alpha V) / eps_proj",
                  x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,), rhs=rhs)
"""


@pytest.fixture(autouse=True)
def _single_thread():
    """Tiny tensors: one intra-op thread is faster and immune to oversubscription."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def tiny_model(system="vanderpol", seed=0, **overrides) -> coils.CoILSModel:
    """A seeded, untrained float64 CoILS model with 8-unit hidden layers."""
    torch.manual_seed(seed)
    system = coils.get_system(system)
    return coils.CoILSModel(system, coils.ModelConfig(**{**TINY, **overrides})).double()


def decay_rhs(x, u, m, p):
    return [-x[0] + 0 * u[0], -x[1]]


def decay_system() -> coils.System:
    return coils.System(name="decay", formula="xdot = -x", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                        rhs=decay_rhs)


def zero_model(system: coils.System, dtype=torch.float64) -> coils.CoILSModel:
    """The closed-form CoILS model: all network parameters zero, alpha = 2, eps_pd = 0.5."""
    model = coils.CoILSModel(system, coils.ModelConfig(alpha=ALPHA, eps_pd=EPS_PD, **TINY))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
    return model.to(dtype)


def dense_decay_data(cells: int = 128) -> Dataset:
    """The centres of a cells x cells grid on X outside ||x||^2 < eps_proj, u = 0, xdot = -x."""
    centres, _ = cell_centres(np.array([-1.0, -1.0]), np.array([1.0, 1.0]), cells)
    x = centres[(centres**2).sum(1) >= 1e-3]
    return Dataset(x, np.zeros((len(x), 1)), -x)


def sparse_decay_data() -> Dataset:
    """A 4 x 4 grid of spacing 0.5 (points +-0.25, +-0.75): true delta = 0.25 sqrt(2)."""
    g = np.array([-0.75, -0.25, 0.25, 0.75])
    x = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    return Dataset(x, np.zeros((len(x), 1)), -x)


def ring_model(system: coils.System, dtype=torch.float64) -> coils.CoILSModel:
    """The CoILS model of the RING counterexample: g_V = g_u = 0, g_f = 0.1 tanh(tanh(x))."""
    model = coils.CoILSModel(system, coils.ModelConfig(alpha=2.0, eps_pd=0.01, **TINY))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
        for layer, gain in zip(model.g_f.linears, (1.0, 1.0, 0.1)):
            layer.weight[0, 0] = gain
            layer.weight[1, 1] = gain
    return model.to(dtype)


def grid_data(system: coils.System, cells: int) -> Dataset:
    """The cell centres of a cells x cells grid of X, u = 0, labelled by the true f."""
    x, _ = cell_centres(np.asarray(system.x_lb), np.asarray(system.x_ub), cells)
    u = np.zeros((len(x), 1))
    with torch.no_grad():
        xdot = system.f(torch.tensor(x), torch.tensor(u)).numpy()
    return Dataset(x, u, xdot)


@pytest.fixture
def write_ring_file(tmp_path):
    """Write the RING system to tmp_path/ring.py; returns "path:RING"."""

    def write():
        path = tmp_path / "ring.py"
        path.write_text(textwrap.dedent(RING_SOURCE))
        return f"{path}:RING"

    return write


@pytest.fixture
def ring(write_ring_file):
    """(system, float64 model, spec, make_grid_data) of the RING counterexample."""
    system = coils.get_system(write_ring_file())
    model = ring_model(system)
    return system, model, model_spec(model), lambda cells: grid_data(system, cells)


@pytest.fixture
def make_ring_model():
    return ring_model


@pytest.fixture
def make_model():
    """Factory ``make_model(system, seed, **config)``: a seeded, untrained float64 tiny model."""
    return tiny_model


@pytest.fixture
def small_settings():
    return SMALL


@pytest.fixture
def closed_form_settings():
    return CLOSED_FORM_SETTINGS


@pytest.fixture
def decay_data():
    """Factories of the closed-form datasets: ``dense`` (grid centres) and ``sparse`` (4 x 4)."""
    return {"dense": dense_decay_data, "sparse": sparse_decay_data}


@pytest.fixture
def decay():
    """(system, float64 zero model, its ModelSpec) of the closed-form case."""
    system = decay_system()
    model = zero_model(system)
    return system, model, model_spec(model)


@pytest.fixture
def write_decay_file(tmp_path):
    """Write the closed-form user system to tmp_path/decay.py; returns "path:DECAY"."""

    def write(name="decay.py"):
        path = tmp_path / name
        path.write_text(textwrap.dedent(DECAY_SOURCE))
        return f"{path}:DECAY"

    return write


@pytest.fixture(scope="session")
def closed_form_checks():
    """theorem2_check of the closed form at r = 0.9 on the dense and the sparse dataset."""
    from verify.checks._theorem2 import theorem2_check

    system = decay_system()
    model = zero_model(system)
    spec = model_spec(model)
    return {name: theorem2_check(model, spec, system, data, 0.9, CLOSED_FORM_SETTINGS)
            for name, data in (("dense", dense_decay_data()), ("sparse", sparse_decay_data()))}
