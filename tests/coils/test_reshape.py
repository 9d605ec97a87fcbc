"""Reshaping V (coils/reshape.py): only g_V moves, and the largest sublevel set of V inside X grows."""
from __future__ import annotations

import numpy as np
import torch

import coils
from coils.config import ModelConfig
from coils.data import label, sample_dataset, uniform_states
from coils.reshape import ReshapeConfig, boundary_states, reshape_lyapunov

SYSTEM = coils.get_system("vanderpol")
SHORT = ReshapeConfig(steps=100, states=500, data_batch=250, lr=1e-3)


def _model(seed: int = 3) -> coils.CoILSModel:
    """A small untrained model whose V grows 8 times faster along z than along zdot."""
    torch.manual_seed(seed)
    model = coils.CoILSModel(SYSTEM, ModelConfig(hidden_f=(16,), hidden_u=(16,), hidden_v=(16, 16)))
    with torch.no_grad():
        model.g_v.linears[0].weight[:, 0] *= 8.0
    return model


def _closed_loop_samples(model, n: int = 2000):
    states = uniform_states(SYSTEM, n, np.random.default_rng(0))
    with torch.no_grad():
        controls = model.double().u_star(torch.tensor(states)).numpy()
    model.float()
    return label(SYSTEM, states, controls, "closed loop")


def _inscribed_share(model, k: int = 101) -> float:
    """Share of a k x k grid of X inside {V <= min of V on the boundary of X}."""
    axes = [np.linspace(lo, hi, k) for lo, hi in zip(SYSTEM.x_lb, SYSTEM.x_ub)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
    with torch.no_grad():
        values = model.double().V(torch.tensor(grid)).numpy()
    model.float()
    edge = np.isin(grid[:, 0], SYSTEM.x_lb[:1] + SYSTEM.x_ub[:1]) | np.isin(grid[:, 1], SYSTEM.x_lb[1:] + SYSTEM.x_ub[1:])
    return float((values <= values[edge].min()).mean())


def test_boundary_states_lie_on_the_faces_of_the_box():
    lower, upper = torch.tensor([-1.0, -2.0, 0.0]), torch.tensor([1.0, 3.0, 0.5])
    states = boundary_states(lower, upper, 600, torch.Generator().manual_seed(0))
    on_face = (states == lower) | (states == upper)
    assert on_face.any(-1).all() and ((states >= lower) & (states <= upper)).all()
    faces = torch.where(states == lower, 0, torch.where(states == upper, 1, -1))
    assert len({(i, int(side)) for row in faces for i, side in enumerate(row) if side >= 0}) == 6  # every face


def test_reshaping_moves_only_g_v_and_enlarges_the_inscribed_sublevel_set():
    model = _model()
    closed_loop, data = _closed_loop_samples(model), sample_dataset(SYSTEM, 2000, 0)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    share_before = _inscribed_share(model)
    reshape_lyapunov(model, closed_loop, data, excluded_radius=0.065, config=SHORT)
    after = model.state_dict()
    for key, value in before.items():
        assert torch.equal(after[key], value) != key.startswith("g_v."), key
    assert all(p.requires_grad for p in model.parameters())
    assert _inscribed_share(model) > share_before + 0.1, (share_before, _inscribed_share(model))


def test_reshaping_is_reproducible_from_its_seed():
    results = []
    for _ in range(2):
        model = _model()
        reshape_lyapunov(model, _closed_loop_samples(model, 500), sample_dataset(SYSTEM, 500, 0), 0.065,
                         ReshapeConfig(steps=5, states=200, data_batch=100, seed=7))
        results.append(model.state_dict())
    assert all(torch.equal(results[0][key], results[1][key]) for key in results[0])
