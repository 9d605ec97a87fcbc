"""Training: epochs=0, that a short fit helps, reproducibility, and the recorded metrics."""
from __future__ import annotations

import importlib
from dataclasses import replace

import numpy as np
import pytest
import torch

from coils import CoILSModel, InputError, ModelConfig, TrainConfig, get_system, sample_dataset, train

SYSTEM = get_system("vanderpol")
CONFIG = ModelConfig(hidden_f=(16, 16), hidden_u=(16, 16), hidden_v=(16, 16))
SHORT = dict(batch_size=100, lr=1e-2, n_samples=2000, seed=0)
TRAIN_MODULE = importlib.import_module("coils.train")  # the name coils.train is the function


def _single_threaded(fn):
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return fn()
    finally:
        torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def data():
    return sample_dataset(SYSTEM, 2000, seed=0)


@pytest.fixture(scope="module")
def untrained(data):
    return _single_threaded(lambda: train(SYSTEM, data, CONFIG, TrainConfig(epochs=0, **SHORT)))


@pytest.fixture(scope="module")
def trained(data):
    return _single_threaded(lambda: train(SYSTEM, data, CONFIG, TrainConfig(epochs=5, **SHORT)))


def _residuals(model, dataset):
    x, u, xdot = dataset.tensors(torch.float32)
    with torch.no_grad():
        return (xdot - model.f_star(x, u)).norm(dim=-1).double().numpy()


def test_zero_epochs_returns_the_initial_model(untrained, data):
    torch.manual_seed(SHORT["seed"])
    fresh = CoILSModel(SYSTEM, CONFIG)
    for key, value in fresh.state_dict().items():
        assert torch.equal(untrained.model.state_dict()[key], value), key
    assert untrained.loss_history == ()
    assert untrained.metrics["final_train_loss"] is None
    # its metrics are those of the held-out split, recomputed here
    _, validation = data.split(TrainConfig().val_fraction, SHORT["seed"])
    norms = _residuals(untrained.model, validation)
    metrics = untrained.metrics["validation"]
    assert metrics["n"] == len(validation) == 200
    assert metrics["residual_mean"] == pytest.approx(norms.mean(), rel=1e-6)
    assert metrics["residual_max"] == pytest.approx(norms.max(), rel=1e-6)
    assert norms.mean() <= metrics["residual_p99"] <= norms.max() + 1e-9


def test_short_training_lowers_the_validation_residual(untrained, trained, data):
    before = untrained.metrics["validation"]["residual_mean"]
    after = trained.metrics["validation"]["residual_mean"]
    assert after < 0.5 * before
    assert len(trained.loss_history) == 5 and all(np.isfinite(trained.loss_history))
    assert trained.loss_history[-1] < trained.loss_history[0]
    assert trained.metrics["final_train_loss"] == trained.loss_history[-1]
    # the trained parameters differ from the initial ones
    assert not torch.equal(trained.model.g_f.linears[0].weight, untrained.model.g_f.linears[0].weight)
    _, validation = data.split(TrainConfig().val_fraction, SHORT["seed"])
    assert trained.metrics["validation"]["residual_mean"] == pytest.approx(
        _residuals(trained.model, validation).mean(), rel=1e-6)


def test_trained_model_still_satisfies_theorem1(trained):
    model = trained.model
    generator = torch.Generator().manual_seed(0)
    lb, ub, _ = SYSTEM.bounds(torch.float32)
    x = lb + (ub - lb) * torch.rand(4000, 2, generator=generator)
    with torch.no_grad():
        ev = model.evaluate(x)
    lhs = (ev.grad_V * ev.f_star).sum(-1)
    holds = (ev.grad_V**2).sum(-1) >= model.config.eps_proj
    scale = 1 + (ev.grad_V * ev.f_hat).sum(-1).abs() + model.config.alpha * ev.V
    assert torch.all((lhs + model.config.alpha * ev.V)[holds] <= 1e-5 * scale[holds])


@pytest.mark.slow
def test_training_is_reproducible():
    small = sample_dataset(SYSTEM, 600, seed=1)
    config = TrainConfig(epochs=2, batch_size=100, lr=1e-2, n_samples=600, seed=3)
    a = _single_threaded(lambda: train(SYSTEM, small, CONFIG, config))
    b = _single_threaded(lambda: train(SYSTEM, small, CONFIG, config))
    assert a.loss_history == b.loss_history
    assert a.model.state_dict().keys() == b.model.state_dict().keys()
    for key, value in a.model.state_dict().items():
        assert torch.equal(b.model.state_dict()[key], value), key
    other = _single_threaded(lambda: train(SYSTEM, small, CONFIG, TrainConfig(
        epochs=2, batch_size=100, lr=1e-2, n_samples=600, seed=4)))
    assert not torch.equal(other.model.g_v.linears[0].weight, a.model.g_v.linears[0].weight)


def test_progress_callback():
    small = sample_dataset(SYSTEM, 300, seed=2)
    calls = []
    result = _single_threaded(lambda: train(
        SYSTEM, small, CONFIG, TrainConfig(epochs=3, batch_size=100, n_samples=300),
        progress=lambda epoch, epochs, loss: calls.append((epoch, epochs, loss))))
    assert [c[:2] for c in calls] == [(1, 3), (2, 3), (3, 3)]
    assert tuple(c[2] for c in calls) == result.loss_history


@pytest.mark.parametrize("bad", [dict(epochs=-1), dict(batch_size=0), dict(n_samples=1),
                                 dict(val_fraction=0.0), dict(val_fraction=1.0), dict(local_lqr="yes"),
                                 dict(local_weight=-1.0), dict(lqr_imitation=-1.0), dict(local_radius=0.02),
                                 dict(local_radius=1.5), dict(local_attack_steps=-1), dict(local_attack_steps=1.5)])
def test_train_config_validation(bad):
    with pytest.raises(InputError):
        TrainConfig(**bad)


def test_split_without_training_samples_is_an_input_error():
    small = sample_dataset(SYSTEM, 10, seed=0)
    with pytest.raises(InputError):
        train(SYSTEM, small, CONFIG, TrainConfig(epochs=1, val_fraction=0.99, n_samples=10))


@pytest.mark.parametrize("core", [0.0, 0.0025])
def test_liveness_term_on_a_dead_lyapunov_function(core):
    """With g_V = 0, s(x) = g_V(x) - g_V(0) = 0 everywhere: every state falls short of the bowl
    m q(x), q = sum_i (x_i / h_i)^2, by exactly m q(x); the relative form divides by m (q + core)."""
    from coils.train import _half_widths, _lyapunov_excess, _liveness

    system = get_system("vanderpol")
    model = CoILSModel(system, ModelConfig(hidden_f=(4,), hidden_u=(4,), hidden_v=(4,))).double()
    with torch.no_grad():
        for parameter in model.g_v.parameters():
            parameter.zero_()
    config = TrainConfig(v_live_margin=0.5, v_live_core=core)
    x = torch.tensor([[0.013, 0.0], [1.3, -1.3], [0.0, 0.0]], dtype=torch.float64)
    q = ((x / _half_widths(system, x.dtype)) ** 2).sum(-1)
    expected = ((0.5 * q) ** 2 if core == 0 else (q / (q + core)) ** 2).mean()
    excess = _lyapunov_excess(model, x)
    assert torch.equal(excess, model.evaluate(x).lyapunov_excess)
    assert _liveness(excess, x, _half_widths(system, x.dtype), config).item() == pytest.approx(expected.item(), rel=1e-12)
    if core:  # the state at 1% of the half-width counts (0.04 of the far one), not 1e-8 of it
        assert (q[0] / (q[0] + core)) ** 2 / (q[1] / (q[1] + core)) ** 2 > 1e-3


def _fit_twice(monkeypatch, compile_function, data, config):
    """fit with torch.compile replaced by ``compile_function``, and the same fit eagerly."""
    results = []
    for replacement in (compile_function, None):
        torch.manual_seed(0)
        model = CoILSModel(SYSTEM, CONFIG)
        if replacement is not None:
            monkeypatch.setattr(torch, "compile", replacement)
        fitted = _single_threaded(lambda: TRAIN_MODULE.fit(
            model, data, config if replacement is not None else replace(config, compile=False)))
        monkeypatch.undo()
        results.append((fitted, model))
    return results


@pytest.mark.slow
def test_failed_compilation_warns_and_trains_eagerly(monkeypatch, data):
    """A compiler that fails on the probe step: a warning, then exactly the eager run."""
    def failing_compile(function, **options):
        def compiled(*args):
            raise RuntimeError("no C++ compiler\ndetails")
        return compiled

    monkeypatch.setattr(TRAIN_MODULE, "COMPILE_MIN_STEPS", 1)
    config = TrainConfig(epochs=2, **SHORT)
    with pytest.warns(RuntimeWarning, match="torch.compile failed .RuntimeError: no C.. compiler.; training"):
        (failed, model_a), (eager, model_b) = _fit_twice(monkeypatch, failing_compile, data, config)
    assert failed.compiled is False and eager.compiled is False
    assert failed.history == eager.history
    for key, value in model_a.state_dict().items():
        assert torch.equal(model_b.state_dict()[key], value), key


@pytest.mark.parametrize("min_steps", [40, 41])
def test_only_runs_of_at_least_the_minimum_steps_are_compiled(monkeypatch, data, min_steps):
    calls = []

    def recording_compile(function, **options):  # returns the eager function: only the decision is tested
        calls.append((function, options))
        return function

    monkeypatch.setattr(TRAIN_MODULE, "COMPILE_MIN_STEPS", min_steps)
    config = TrainConfig(epochs=2, **SHORT)  # 2 epochs of 2000 / 100 = 20 batches
    (fitted, _), _ = _fit_twice(monkeypatch, recording_compile, data, config)
    assert fitted.compiled is (min_steps <= 40) and len(calls) == (min_steps <= 40)
    assert all(options == {"options": TRAIN_MODULE.COMPILE_OPTIONS} for _, options in calls)


def test_compiled_probe_leaves_no_gradient(monkeypatch, data):
    """The probe's backward pass must not leak into the first optimizer step: a 'compiler'
    that returns the eager function gives bit-identical training, flagged as compiled."""
    monkeypatch.setattr(TRAIN_MODULE, "COMPILE_MIN_STEPS", 1)
    (probed, model_a), (eager, model_b) = _fit_twice(monkeypatch, lambda function, **options: function, data,
                                                     TrainConfig(epochs=1, **SHORT))
    assert probed.compiled is True and eager.compiled is False
    assert probed.history == eager.history
    for key, value in model_a.state_dict().items():
        assert torch.equal(model_b.state_dict()[key], value), key


@pytest.mark.slow
def test_compiled_training_matches_eager_training(monkeypatch, data):
    """torch.compile really runs (TorchInductor) and rounds only a little differently."""
    monkeypatch.setattr(TRAIN_MODULE, "COMPILE_MIN_STEPS", 1)
    (compiled, model_a), (eager, model_b) = _fit_twice(monkeypatch, torch.compile, data,
                                                       TrainConfig(epochs=2, **SHORT))
    assert compiled.compiled is True
    np.testing.assert_allclose(compiled.history, eager.history, rtol=1e-3)
    x = data.tensors(torch.float32)[0]
    with torch.no_grad():
        torch.testing.assert_close(model_a.V(x), model_b.V(x), rtol=1e-3, atol=1e-4)


def test_a_last_partial_batch_runs_eagerly(monkeypatch, data):
    """The compiled objective sees only full batches (no second compilation for the remainder)."""
    sizes = []

    def recording_compile(function, **options):
        def compiled(model, x, *args):
            sizes.append(x.shape[0])
            return function(model, x, *args)
        return compiled

    monkeypatch.setattr(TRAIN_MODULE, "COMPILE_MIN_STEPS", 1)
    config = TrainConfig(epochs=1, **{**SHORT, "batch_size": 150})  # 13 batches of 150, one of 50
    (fitted, model_a), (eager, model_b) = _fit_twice(monkeypatch, recording_compile, data, config)
    assert fitted.compiled and sizes == [150] * 14  # the probe and 13 full batches
    assert fitted.history == eager.history


def _loss(model, data):
    x, u, xdot = data.tensors(torch.float32)
    return ((model.f_star(x[:64], u[:64]) - xdot[:64]) ** 2).sum()


def test_contiguous_parameters_are_views_of_the_optimised_leaves(data):
    """Inside the block backward accumulates into the leaves' gradients and Adam on the two
    leaves moves the model exactly as Adam on its parameters; afterwards each parameter has
    storage of its own, keeps its values and has no gradient."""
    torch.manual_seed(0)
    model, reference = CoILSModel(SYSTEM, CONFIG), CoILSModel(SYSTEM, CONFIG)
    reference.load_state_dict(model.state_dict())
    groups = [list(model.g_u.parameters()) + list(model.g_f.parameters()), list(model.g_v.parameters())]
    optimizer = torch.optim.Adam(reference.parameters(), lr=1e-2)
    with TRAIN_MODULE.contiguous_parameters(groups) as leaves:
        assert [leaf.numel() for leaf in leaves] == [sum(p.numel() for p in g) for g in groups]
        for group, leaf in zip(groups, leaves):
            assert all(p.untyped_storage().data_ptr() == leaf.untyped_storage().data_ptr() for p in group)
        ours = torch.optim.Adam(leaves, lr=1e-2)
        for _ in range(3):
            ours.zero_grad(set_to_none=False)
            _loss(model, data).backward()
            optimizer.zero_grad()
            _loss(reference, data).backward()
            expected = [torch.cat([p.grad.reshape(-1) for p in getattr(reference, name).parameters()])
                        for name in ("g_u", "g_f", "g_v")]
            torch.testing.assert_close(leaves[0].grad, torch.cat(expected[:2]), rtol=0, atol=0)
            torch.testing.assert_close(leaves[1].grad, expected[2], rtol=0, atol=0)
            ours.step()
            optimizer.step()
        final = [leaf.detach().clone() for leaf in leaves]
    for key, value in reference.state_dict().items():
        assert torch.equal(model.state_dict()[key], value), key
    parameters = [p for g in groups for p in g]
    assert all(p.grad is None for p in parameters)
    assert len({p.untyped_storage().data_ptr() for p in parameters}) == len(parameters)
    torch.testing.assert_close(torch.cat([p.detach().reshape(-1) for p in groups[1]]), final[1], rtol=0, atol=0)


CARTPOLE = get_system("cartpole")
CARTPOLE_SHORT = dict(epochs=1, n_samples=2000, compile=False, seed=0)


def _cartpole(mode: str):
    data = sample_dataset(CARTPOLE, CARTPOLE_SHORT["n_samples"], seed=0)
    return train(CARTPOLE, data, ModelConfig(), TrainConfig(local_lqr=mode, **CARTPOLE_SHORT))


def test_a_four_state_system_starts_from_its_local_lqr_and_its_closed_loop_is_hurwitz():
    """One epoch on 2000 samples of the cart-pole (4 states: ``auto`` turns the local LQR on):
    the true closed loop's linearization at the origin is Hurwitz, and the model file's metrics
    record the LQR it started from, whose A + B K is Hurwitz."""
    result = _cartpole("auto")
    lin, lqr = result.metrics["linearization"], result.metrics["local_lqr"]
    assert lin["decides"] == "true" and lin["true"] < 0 and lin["hurwitz"] is True
    assert lqr["abscissa"] < 0 and len(lqr["K"]) == 1 and len(lqr["K"][0]) == 4 and lqr["decay"] > 0


@pytest.mark.slow
def test_without_the_local_lqr_the_same_budget_leaves_the_cartpole_unstable():
    """The ingredient matters: the same budget without it (``off``) leaves the origin unstable."""
    result = _cartpole("off")
    assert result.metrics["local_lqr"] is None and result.metrics["linearization"]["true"] > 0


def test_planar_systems_keep_the_recipe_without_the_local_lqr(data):
    """``auto`` leaves the local LQR off below 4 states: the Van der Pol model trained with it
    is the one trained with ``off``, parameter for parameter."""
    short = dict(SHORT, epochs=1, compile=False)
    auto, off = (_single_threaded(lambda: train(SYSTEM, data, CONFIG, TrainConfig(local_lqr=mode, **short)))
                 for mode in ("auto", "off"))
    assert auto.metrics["local_lqr"] is None
    assert all(torch.equal(a, b) for a, b in zip(auto.model.state_dict().values(), off.model.state_dict().values()))


def test_the_local_lqr_asked_of_a_control_affine_model_is_refused_in_a_warning(data):
    config = ModelConfig(hidden_f=(8, 8), hidden_v=(8, 8), variant="control_affine")
    with pytest.warns(RuntimeWarning, match="control-affine model"):
        result = train(SYSTEM, data, config, TrainConfig(local_lqr="on", **dict(SHORT, epochs=1, compile=False)))
    assert result.metrics["local_lqr"] is None


def test_counterexample_states_are_redrawn_attacked_and_trained_on_every_epoch(data, monkeypatch):
    """With the local LQR on, ``local_attack_steps`` redraws the local states every epoch and moves
    them up their shortfall (:func:`coils.train.attacked_states`, once per epoch, with the
    configured radius and steps); exactly those states reach the objective's local decrease term
    in that epoch, beside the unchanged data; the run is reproducible, and without the local LQR
    the setting is refused in a warning."""
    import importlib

    training = importlib.import_module("coils.train")  # the module: the package's ``train`` is the function
    attacked, seen = [], []
    attack, objective = training.attacked_states, training.TrainObjective.__call__

    def recording_attack(model, terms, x, steps, outer):
        attacked.append((attack(model, terms, x, steps, outer), steps, outer))
        return attacked[-1][0]

    def recording_objective(self, x, u, xdot, *near):
        seen.append((len(attacked), x, near))
        return objective(self, x, u, xdot, *near)

    monkeypatch.setattr(training, "attacked_states", recording_attack)
    monkeypatch.setattr(training.TrainObjective, "__call__", recording_objective)

    def run(**fields):
        torch.manual_seed(0)
        model = CoILSModel(SYSTEM, CONFIG)
        config = TrainConfig(**dict(SHORT, epochs=2, compile=False, warm_start_steps=20), **fields)
        _single_threaded(lambda: training.fit(model, data, config))
        return list(model.state_dict().values())

    first = run(local_lqr="on", local_attack_steps=2, local_radius=0.5)
    assert [(len(x), steps, outer) for x, steps, outer in attacked] == [(len(data), 2, 0.5)] * 2
    key = torch.randn(SYSTEM.state_dim, dtype=torch.float32, generator=torch.Generator().manual_seed(0))
    data_x = data.tensors(torch.float32)[0]
    for epoch in (1, 2):
        near = torch.cat([n[0] for k, _, n in seen if k == epoch])
        states = torch.cat([x for k, x, _ in seen if k == epoch])
        assert torch.equal(torch.sort(near @ key).values, torch.sort(attacked[epoch - 1][0] @ key).values)
        assert torch.equal(torch.sort(states @ key).values, torch.sort(data_x @ key).values)
    assert not torch.equal(attacked[0][0], attacked[1][0])
    again = run(local_lqr="on", local_attack_steps=2, local_radius=0.5)
    assert all(torch.equal(a, b) for a, b in zip(first, again))
    with pytest.warns(RuntimeWarning, match="local_attack_steps is ignored"):
        run(local_lqr="off", local_attack_steps=2)
    assert len(attacked) == 4
