"""coils-check replays a local-data proof from the data and the stated bounds alone, and rejects
it tampered: a sample swapped for one that proves nothing, a row that is not the data's, the level
raised, the data or the stated bound changed. Its bound of the true Vdot from one sample lies
above the true Vdot sampled densely, for f known only through a stated L_f and for f's formula.

The case: V = 0.5 ||x||^2 and u* = 0 (the all-zero model), f = -x known to the user only as a
torch function with L_f = 1 stated, data on a grid of X labelled by f; the local-data check
passes under that assumption with the excluded ball of radius 0.2.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

import coils
import verify
from checker._cli import main as check_main
from checker._data import DataBound, replay_local_data
from checker._model import Model
from coils.data import Dataset, save_dataset
from verify._settings import VerifySettings

SETTINGS = VerifySettings(local_initial=16, local_max_cells=20000, max_boxes=800, excluded_fraction=0.2)
PROOF = "certificate.local_data.proof.npy"

SOURCE = """
    import torch
    from coils import System

    DECAY = System(name="decay", formula="xdot = -x", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                   torch_f=lambda x, u: -x + 0 * u, lipschitz_bound={bound})
"""


def zero_model(system: coils.System) -> coils.CoILSModel:
    """Every network parameter zero: V = 0.5 ||x||^2 (eps_pd = 0.5) and u* = 0, in float64."""
    model = coils.CoILSModel(system, coils.ModelConfig(eps_pd=0.5, hidden_f=(4,), hidden_u=(4,), hidden_v=(4,)))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
    return model.double()


def grid_data(system: coils.System, cells: int) -> Dataset:
    """The centres of a cells x cells grid of X, u = 0, labelled by f."""
    axis = -1 + (np.arange(cells) + 0.5) * 2 / cells
    x = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    u = np.zeros((len(x), 1))
    with torch.no_grad():
        return Dataset(x, u, system.f(torch.tensor(x), torch.tensor(u)).numpy())


def _system(folder: Path, bound: float = 1.0) -> coils.System:
    path = folder / "decay.py"
    path.write_text(textwrap.dedent(SOURCE.format(bound=bound)))
    return coils.get_system(f"{path}:DECAY")


@pytest.fixture(scope="module")
def proven(tmp_path_factory):
    """The folder of a local-data certificate passed under the stated L_f, its proof, model and data."""
    folder = tmp_path_factory.mktemp("local_data")
    system = _system(folder)
    save_dataset(folder / "data.npz", grid_data(system, 40))
    coils.save_checkpoint(folder / "model.pt", zero_model(system), train_config=None,
                          dataset={"kind": "file", "path": "data.npz"}, metrics={})
    certificate = verify.certify_file(folder / "model.pt", system=system, data=str(folder / "data.npz"),
                                      checks=["local_data"], settings=SETTINGS, workers=1)
    assert certificate.checks["local_data"].status == "pass_under_assumptions"
    assert certificate.claim.checks == ("local_data",)
    certificate.write(folder / "certificate.json")
    return folder


def _copy(proven: Path, tmp_path: Path) -> Path:
    for name in ("model.pt", "data.npz", "decay.py", "certificate.json", PROOF):
        shutil.copy(proven / name, tmp_path / name)
    return tmp_path


def _replay(folder: Path, system=None, data=None):
    return replay_local_data(folder / "certificate.json", folder / "model.pt", system or _system(folder), data)


def _forge(folder: Path, rows: np.ndarray | None = None, level_factor: float = 1.0, bound=None) -> None:
    """Edit the proof, the level or the stated bound, and re-hash the proof as a forger would."""
    path, proof = folder / "certificate.json", folder / PROOF
    document = json.loads(path.read_text())
    if rows is not None:
        buffer = io.BytesIO()
        np.save(buffer, rows, allow_pickle=False)
        proof.write_bytes(buffer.getvalue())
    check = document["checks"]["local_data"]
    check["details"]["proof"]["sha256"] = hashlib.sha256(proof.read_bytes()).hexdigest()
    check["terms"]["level"]["value"] *= level_factor
    if bound is not None:
        document["system"]["stated_lipschitz_bound"] = bound
        check["terms"]["L_f"]["value"] = bound
    path.write_text(json.dumps(document))


def test_an_untouched_local_data_proof_is_replayed(proven, tmp_path):
    folder = _copy(proven, tmp_path)
    result = _replay(folder)
    assert result.accepted, result.failures
    assert result.claim.startswith("if the stated assumptions hold, every true trajectory starting in {V <= ")
    rows = np.load(folder / PROOF)
    assert result.cells == len(rows) and (rows[:, -1] >= 0).sum() > 0.5 * len(rows)


def test_the_cli_replays_a_claim_resting_on_the_local_data_check(proven, tmp_path, capsys):
    folder = _copy(proven, tmp_path)
    code = check_main([str(folder / "certificate.json"), "--system", f"{folder / 'decay.py'}:DECAY", "--quiet"])
    out = capsys.readouterr().out
    assert code == 0 and out.startswith("replayed the local-data proof (") and "if the stated assumptions hold" in out


def test_a_sample_swapped_for_a_far_one_is_rejected(proven, tmp_path, monkeypatch):
    """The proving samples of the three decrease cells nearest the origin replaced by the data's
    row farthest from it: a bound from there cannot prove them, whatever the splits (8 halvings
    here, not the checker's 12: the last four would only spend the box budget, 28 s)."""
    monkeypatch.setattr("checker._replay.MAX_DEPTH", 8)
    folder = _copy(proven, tmp_path)
    rows = np.load(folder / PROOF)
    data = np.load(folder / "data.npz")
    far = int(np.argmax((data["x"] ** 2).sum(1)))
    centres = 0.5 * (rows[:, :2] + rows[:, 2:4])
    used = np.flatnonzero(rows[:, -1] >= 0)
    nearest = used[np.argsort((centres[used] ** 2).sum(1))[:3]]
    rows[nearest, -1] = far
    _forge(folder, rows=rows)
    result = _replay(folder)
    assert not result.accepted and "undecided" in result.failures[0]


@pytest.mark.parametrize("value, reason", [(0.5, "not a row"), (-2.0, "not a row"), (1e9, "not a row")])
def test_a_sample_that_is_not_a_row_of_the_data_is_rejected(proven, tmp_path, value, reason):
    folder = _copy(proven, tmp_path)
    rows = np.load(folder / PROOF)
    rows[np.argmax(rows[:, -1] >= 0), -1] = value
    _forge(folder, rows=rows)
    result = _replay(folder)
    assert not result.accepted and reason in result.failures[0]


def test_a_raised_level_is_rejected(proven, tmp_path):
    folder = _copy(proven, tmp_path)
    _forge(folder, level_factor=1.5)
    result = _replay(folder)
    assert not result.accepted and ("refuted" in result.failures[0] or "undecided" in result.failures[0])


def test_a_lowered_stated_bound_is_not_the_users_assumption(proven, tmp_path):
    """The certificate edited to rest on L_f <= 0.5: the user's system states 1, so the replay
    refuses it; and a system stating 0.5 is another system than the one the data were taken from,
    which the records show too."""
    folder = _copy(proven, tmp_path)
    _forge(folder, bound=0.5)
    result = _replay(folder)
    assert not result.accepted and "stated_lipschitz_bound" in result.failures[0]
    (tmp_path / "other").mkdir()
    untouched = _copy(proven, tmp_path / "other")
    result = _replay(untouched, system=_system(untouched, bound=0.5))
    assert not result.accepted and "stated_lipschitz_bound" in result.failures[0]


def test_a_controller_saturated_beyond_u_is_rejected(proven, tmp_path):
    """The model file's u_lim raised to 2 (U is [-1, 1]) and re-hashed: u* could leave U, where the
    stated L_f says nothing of f, so the replay refuses the model before any arithmetic."""
    folder = _copy(proven, tmp_path)
    payload = torch.load(folder / "model.pt", weights_only=True)
    payload["u_lim"] = [2.0]
    torch.save(payload, folder / "model.pt")
    path = folder / "certificate.json"
    document = json.loads(path.read_text())
    document["model"]["sha256"] = hashlib.sha256((folder / "model.pt").read_bytes()).hexdigest()
    path.write_text(json.dumps(document))
    result = _replay(folder)
    assert not result.accepted and "not at the system's u_lim" in result.failures[0]


def test_the_words_say_what_the_replay_rested_on(proven, tmp_path):
    """A data-only certificate relabelled a plain pass is still replayed with its condition; a
    system with f's formula is not the system of a certificate whose f had none."""
    folder = _copy(proven, tmp_path)
    path = folder / "certificate.json"
    document = json.loads(path.read_text())
    document["checks"]["local_data"]["status"] = "pass"
    path.write_text(json.dumps(document))
    result = _replay(folder)
    assert result.accepted and result.claim.startswith("if the stated assumptions hold")
    with_formula = dataclasses.replace(_system(folder), torch_f=None, rhs=lambda x, u, m, p: [-x[0] + 0 * u[0], -x[1]])
    result = _replay(folder, system=with_formula)
    assert not result.accepted and "sound_bounds_of_f" in result.failures[0]


def test_the_cli_replays_the_proof_the_claim_rests_on_whatever_else_passed(proven, tmp_path, capsys):
    """A passed stability check beside a claim resting on local_data does not turn the replay to
    the grid proof; an asymptotic claim resting on local_data (no stability proof continues its
    ball) is refused."""
    folder = _copy(proven, tmp_path)
    path = folder / "certificate.json"
    document = json.loads(path.read_text())
    document["checks"]["stability"] = {"status": "pass"}
    document["required"] = ["local_data", "stability"]
    path.write_text(json.dumps(document))
    argv = [str(path), "--system", f"{folder / 'decay.py'}:DECAY", "--quiet"]
    assert check_main(argv) == 0 and capsys.readouterr().out.startswith("replayed the local-data proof (")
    document["claim"]["level"] = "asymptotic"
    path.write_text(json.dumps(document))
    assert check_main(argv) == 1 and "rests on the local_data check" in capsys.readouterr().out


NOISY_SOURCE = """
    import numpy as np
    from coils import System

    def noise(x, u):  # stated on X x U only
        return np.where(np.all(np.abs(x) <= 1, axis=1), 0.01, np.nan)

    DECAY = System(name="decay", formula="xdot = -x", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                   torch_f=lambda x, u: -x + 0 * u, lipschitz_bound=1.0, label_noise=noise)
"""


def test_a_label_noise_stated_on_x_times_u_only_is_asked_there_only(tmp_path):
    """Samples outside X x U are used by no check, so a noise bound stated on X x U alone (NaN
    beyond) is never asked there, by the prover or the checker."""
    (tmp_path / "decay.py").write_text(textwrap.dedent(NOISY_SOURCE))
    system = coils.get_system(f"{tmp_path / 'decay.py'}:DECAY")
    inside = grid_data(system, 40)
    data = Dataset(np.vstack([inside.x, [[1.5, 0.0]]]), np.vstack([inside.u, [[0.0]]]),
                   np.vstack([inside.xdot, [[-1.5, 0.0]]]))
    save_dataset(tmp_path / "data.npz", data)
    coils.save_checkpoint(tmp_path / "model.pt", zero_model(system), train_config=None,
                          dataset={"kind": "file", "path": "data.npz"}, metrics={})
    certificate = verify.certify_file(tmp_path / "model.pt", system=system, data=str(tmp_path / "data.npz"),
                                      checks=["local_data"], settings=SETTINGS, workers=1)
    assert certificate.checks["local_data"].status == "pass_under_assumptions"
    certificate.write(tmp_path / "certificate.json")
    result = replay_local_data(tmp_path / "certificate.json", tmp_path / "model.pt", system)
    assert result.accepted, result.failures


@pytest.mark.parametrize("bound", [-1.0, 10**400, float("inf"), True, "1"])
def test_a_stated_lipschitz_bound_must_be_a_finite_bound(bound):
    with pytest.raises(coils.errors.InputError, match="lipschitz_bound must be a finite bound"):
        coils.System(name="s", formula="?", x_lb=(-1,), x_ub=(1,), u_lim=(1.0,), lipschitz_bound=bound)


def test_other_data_are_rejected(proven, tmp_path):
    folder = _copy(proven, tmp_path)
    data = np.load(folder / "data.npz")
    save_dataset(folder / "other.npz", Dataset(data["x"], data["u"], 0.9 * data["xdot"]))
    result = _replay(folder, data=folder / "other.npz")
    assert not result.accepted and "not the certificate's" in result.failures[0]


def _random_model(system: coils.System, seed: int) -> coils.CoILSModel:
    torch.manual_seed(seed)
    model = coils.CoILSModel(system, coils.ModelConfig(hidden_f=(8,), hidden_u=(8,), hidden_v=(8, 8)))
    return model.double()


def _pendulum_like(x, u, m, p):
    return [x[1], -m.sin(x[0]) - 0.3 * x[1] + u[0]]


@pytest.mark.parametrize("formula", [True, False])
def test_the_bound_from_one_sample_lies_above_the_true_vdot(formula):
    """On small random boxes of X, each with the sample nearest it, the checker's bound is above
    the true Vdot at 400 points of the box: with f's formula (closed-loop Jacobian) and with f
    only through its stated L_f (a bound of f's Jacobian norm on X x U: the root of the sum of its
    squared entries is below 1.76). The labels are off by 0.3 against gradV at the sample (the
    worst direction for the bound), stated as label noise where f has no formula: the bound
    without that term, or without the residual of F at the sample, fails (checked by hand)."""
    rng = np.random.default_rng(3)
    system = coils.System(name="swing", formula="pendulum-like", x_lb=(-2, -2), x_ub=(2, 2), u_lim=(1.0,),
                          rhs=_pendulum_like)
    model = _random_model(system, 0)
    checker_model = Model.from_payload(coils.checkpoint.model_payload(model))
    x, u = rng.uniform(-2, 2, (20000, 2)), rng.uniform(-1, 1, (20000, 1))
    tensor = torch.tensor(x, requires_grad=True)
    (downhill,) = torch.autograd.grad(model.V(tensor).sum(), tensor)
    with torch.no_grad():
        exact = system.f(torch.tensor(x), torch.tensor(u)).numpy()
    downhill = downhill.numpy() / np.linalg.norm(downhill.numpy(), axis=1, keepdims=True)
    data = Dataset(x, u, exact - 0.3 * (1 - 1e-9) * downhill)
    stated = system if formula else dataclasses.replace(system, rhs=None, torch_f=system.f, lipschitz_bound=1.76,
                                                        label_noise=0.3)
    bound = DataBound(checker_model, stated, data)
    lo = rng.uniform(-2, 1.95, (200, 2))
    hi = np.minimum(lo + rng.uniform(0.005, 0.05, (200, 2)), 2.0)
    centre = 0.5 * (lo + hi)
    with torch.no_grad():
        graph = np.hstack([centre, model.u_star(torch.tensor(centre)).numpy()])
    rows = cKDTree(np.hstack([x, u])).query(graph)[1]
    _, grad = checker_model.lyapunov(lo, hi)
    upper = bound(grad, lo, hi, rows)
    points = torch.tensor((lo[:, None, :] + (hi - lo)[:, None, :] * rng.uniform(0, 1, (200, 400, 2))).reshape(-1, 2),
                          requires_grad=True)
    (gradient,) = torch.autograd.grad(model.V(points).sum(), points)
    with torch.no_grad():
        vdot = (gradient * system.f(points, model.u_star(points))).sum(1).reshape(200, 400).numpy()
    assert np.all(vdot.max(1) <= upper)
