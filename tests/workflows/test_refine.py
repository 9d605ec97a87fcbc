"""Certificate-guided refinement (workflows/refine, coils-refine): what it writes, where it samples,
and that every certificate it reports is the one coils-verify gives for that round's model."""
from __future__ import annotations

import json
import shutil
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import coils
from coils.checkpoint import load_checkpoint, save_checkpoint
from coils.config import ModelConfig, TrainConfig
from coils.data import load_dataset, sample_dataset, save_dataset
from coils.errors import InputError
from coils.train import train
from workflows.refine import _cli as refine_cli
from coils.files import file_sha256
from verify import checks as registry
from verify.certificate import Certificate, Verdict
from workflows.refine import RefineSettings, refine
from workflows.refine._collect import closed_loop_controls, grid_in_cells, states_around_origin, states_in_cells
from workflows.refine._plan import default_required, finished, guiding_cells
from verify import certify_file
from verify._settings import VerifySettings
from tests.verify.conftest import _single_thread  # noqa: F401  (autouse: one torch thread, as in tests/verify)
from tests.verify.forgery import consistent

#: the local-data check on a coarse partition: about a second per verification
FAST = VerifySettings(local_max_cells=300, local_initial=8)
ONE_ROUND = RefineSettings(rounds=1, samples_per_round=600, epochs=1)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """A small Van der Pol model trained for one epoch on 2000 sampled tuples, and its certificate."""
    torch.set_num_threads(1)
    directory = tmp_path_factory.mktemp("tiny")
    system = coils.get_system("vanderpol")
    config = TrainConfig(epochs=1, n_samples=2000, warm_start_steps=20, v_warmup_steps=5)
    data = sample_dataset(system, config.n_samples, config.seed)
    result = train(system, data, ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8)), config)
    path = directory / "model.pt"
    save_checkpoint(path, result.model, train_config=config, metrics=result.metrics,
                    dataset={"kind": "sampled", "seed": config.seed, "n": len(data), "digest": data.digest})
    certificate = certify_file(str(path), settings=FAST, checks=["local_data"])
    assert certificate.checks["local_data"].status != "pass"  # so there is something to refine
    certificate.write(directory / "certificate.json")
    return path, directory / "certificate.json", certificate.to_json()


def run_verification(*args, **kwargs) -> dict:
    """The JSON document of :func:`verify.certify_file`'s certificate."""
    return certify_file(*args, **kwargs).to_json()


def _without_timings(certificate: dict) -> dict:
    """The certificate without its wall-clock times (the only part that may differ between runs)."""
    return {k: v for k, v in certificate.items() if k != "timings"}


@pytest.mark.slow
def test_every_round_certificate_is_reproduced_by_verifying_its_model(tiny_model, tmp_path):
    model, certificate, _ = tiny_model
    result = refine(str(model), tmp_path / "out", certificate_path=str(certificate), required=["local_data"],
                    settings=RefineSettings(rounds=2, samples_per_round=600, epochs=1),
                    verify_settings=FAST, log=lambda line: None)
    assert [r["round"] for r in result["rounds"]] == [0, 1, 2]
    for record in result["rounds"][1:]:
        reported = json.loads(open(tmp_path / "out" / record["certificate"]).read())  # refine.json names files from OUT
        again = run_verification(str(tmp_path / "out" / record["model"]), settings=FAST, checks=["local_data"])
        assert _without_timings(json.loads(json.dumps(again))) == _without_timings(reported)
        assert record["verdict"] == again["verdict"]
        share = again["checks"]["local_data"]["terms"]["certified_area_fraction_lower"]["value"]
        assert record["local_data"]["certified_area_fraction_lower"] == share
    # the round's model records its data file, which holds the old data plus the new samples
    final = load_checkpoint(tmp_path / "out" / result["rounds"][-1]["model"])
    added = load_dataset(tmp_path / "out" / "round_2" / final.dataset["added"], final.model.system)
    assert final.dataset["kind"] == "refined" and final.dataset["base"]["kind"] == "sampled"
    assert len(added) == 2 * 600 and final.dataset["n"] == 2000 + 2 * 600 == result["rounds"][-1]["samples_total"]
    assert final.metrics["refinement"]["round"] == 2
    summary = json.loads((tmp_path / "out" / "refine.json").read_text())
    assert summary["best_round"] == result["best_round"]
    # a round directory is self-contained: moved elsewhere, its model still verifies the same
    moved = shutil.copytree(tmp_path / "out" / "round_2", tmp_path / "elsewhere")
    again = run_verification(str(moved / "model.pt"), settings=FAST, checks=["local_data"])
    assert again["checks"]["local_data"]["terms"] == reported["checks"]["local_data"]["terms"]


@pytest.mark.slow
def test_a_refined_model_can_be_refined_again(tiny_model, tmp_path):
    model, certificate, _ = tiny_model
    first = refine(str(model), tmp_path / "first", certificate_path=str(certificate), required=["local_data"],
                   settings=ONE_ROUND, verify_settings=FAST, log=lambda line: None)
    again = refine(str(tmp_path / "first" / first["rounds"][1]["model"]), tmp_path / "again",
                   certificate_path=str(tmp_path / "first" / first["rounds"][1]["certificate"]),
                   required=["local_data"], settings=replace(ONE_ROUND, seed=1), verify_settings=FAST,
                   log=lambda line: None)
    record = again["rounds"][1]
    final = load_checkpoint(tmp_path / "again" / record["model"])
    assert final.dataset["base"]["kind"] == "sampled"  # one flat record: the original data and every added sample
    added = load_dataset(tmp_path / "again" / "round_1" / "added.npz", final.model.system)
    assert len(added) == 2 * ONE_ROUND.samples_per_round and record["samples_total"] == 2000 + len(added)
    reproduced = run_verification(str(tmp_path / "again" / record["model"]), settings=FAST, checks=["local_data"])
    reported = json.loads(open(tmp_path / "again" / record["certificate"]).read())
    assert reproduced["checks"]["local_data"]["terms"] == reported["checks"]["local_data"]["terms"]


def test_zero_rounds_changes_nothing(tiny_model, tmp_path):
    model, certificate, _ = tiny_model
    before = file_sha256(model), file_sha256(certificate)
    out = tmp_path / "out"
    code = refine_cli.main([str(model), "--certificate", str(certificate), "--rounds", "0", "--require",
                            "local_data", "-o", str(out), "--quiet"])
    assert code == 3  # the model's own certificate: local_data inconclusive (its cell budget is spent)
    assert not out.exists()
    assert (file_sha256(model), file_sha256(certificate)) == before


def _passed_local_data() -> Certificate:
    from verify import Check

    checks = {"local_data": Check("local_data", "pass", {}, "proven")}
    return Certificate(required=("local_data",), system={}, model={"sha256": None}, dataset={}, checks=checks,
                       settings={}, versions={}, claim=registry.claim_of(checks))


def test_new_samples_lie_in_the_cells_the_certificate_left_open(tiny_model):
    _, _, certificate = tiny_model
    cells = guiding_cells(Certificate.from_json(certificate, claim_of=registry.claim_of), ["local_data"])
    assert len(cells) == len(certificate["checks"]["local_data"]["details"]["unknown_cells"]) > 0
    states = states_in_cells(cells, 5000, np.random.default_rng(0))
    lo, hi = cells[:, None, :2], cells[:, None, 2:]
    inside = np.all((states[None] >= lo) & (states[None] <= hi), axis=-1).any(0)
    assert inside.all()
    # and the certified cells get none: no sample lies in a cell the check proved
    assert guiding_cells(_passed_local_data(), ["local_data"]).size == 0


def test_round_samples_follow_the_closed_loop(tiny_model, tmp_path):
    model, certificate, _ = tiny_model
    refine(str(model), tmp_path / "out", certificate_path=str(certificate), required=["local_data"],
           settings=ONE_ROUND, verify_settings=FAST, log=lambda line: None)
    parent = load_checkpoint(model).model
    data = load_dataset(tmp_path / "out" / "round_1" / "added.npz", parent.system)
    new_x, new_u = data.x, data.u
    cells = guiding_cells(Certificate.read(certificate, claim_of=registry.claim_of), ["local_data"])
    inside = np.all((new_x[None] >= cells[:, None, :2]) & (new_x[None] <= cells[:, None, 2:]), -1).any(0)
    assert inside.all()
    with torch.no_grad():
        u_star = parent.double().u_star(torch.tensor(new_x)).numpy()
    jitter = np.abs(new_u - u_star) / parent.system.u_lim[0]
    assert np.median(jitter) < 3 * ONE_ROUND.control_jitter and np.abs(new_u).max() <= parent.system.u_lim[0]


def test_controls_are_clipped_to_the_input_set():
    model = coils.CoILSModel(coils.get_system("vanderpol"), ModelConfig(hidden_f=(4,), hidden_u=(4,), hidden_v=(4,)))
    u = closed_loop_controls(model, np.zeros((1000, 2)), 10.0, np.random.default_rng(0))
    assert np.abs(u).max() <= model.system.u_lim[0] and np.abs(u).max() == model.system.u_lim[0]


def test_refuses_a_certificate_of_another_model_and_a_used_directory(tiny_model, tmp_path, capsys):
    model, certificate, _ = tiny_model
    other = tmp_path / "other.pt"
    torch.save(torch.load(model, weights_only=True) | {"metrics": {"changed": 1}}, other)
    assert refine_cli.main([str(other), "--certificate", str(certificate), "--require", "local_data",
                            "-o", str(tmp_path / "a")]) == 2
    assert "not a certificate of" in capsys.readouterr().err
    used = tmp_path / "used"
    used.mkdir()
    (used / "keep.txt").write_text("mine")
    assert refine_cli.main([str(model), "--certificate", str(certificate), "--require", "local_data",
                            "-o", str(used)]) == 2
    assert "never overwrites" in capsys.readouterr().err and (used / "keep.txt").read_text() == "mine"
    assert refine_cli.main([str(model), "--rounds", "-1", "-o", str(tmp_path / "b")]) == 2
    assert refine_cli.main([str(model), "--reshape-steps", "-1", "-o", str(tmp_path / "c")]) == 2
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()


def test_data_only_writes_the_states_where_data_is_needed_and_never_calls_f(tiny_model, tmp_path, monkeypatch):
    model, certificate, _ = tiny_model
    data_path = tmp_path / "data.npz"
    save_dataset(data_path, sample_dataset(coils.get_system("vanderpol"), 2000, 0))

    def no_simulator(self, x, u):
        raise AssertionError("data-only refinement called the system's f")

    monkeypatch.setattr(coils.System, "f", no_simulator)
    result = refine(str(model), tmp_path / "out", data=str(data_path), certificate_path=str(certificate),
                    required=["local_data"], settings=replace(ONE_ROUND, measure=True), verify_settings=FAST,
                    log=lambda line: None)
    needed = tmp_path / "out" / result["data_needed"]  # refine.json names files relative to OUT
    with open(needed) as handle:
        assert handle.readline().strip() == "x0,x1,u0"  # a dataset's columns, xdot to be added
    rows = np.loadtxt(needed, delimiter=",", skiprows=1)
    assert rows.shape == (ONE_ROUND.samples_per_round, 3)
    cells = guiding_cells(Certificate.read(certificate, claim_of=registry.claim_of), ["local_data"])
    inside = np.all((rows[None, :, :2] >= cells[:, None, :2]) & (rows[None, :, :2] <= cells[:, None, 2:]), -1)
    assert inside.any(0).all()
    with torch.no_grad():
        value = load_checkpoint(str(model)).model.double().V(torch.as_tensor(rows[:, :2])).numpy()
    assert np.all(np.diff(value) >= 0)  # lowest V first: what can raise the level comes first
    assert len(result["rounds"]) == 1 and not (tmp_path / "out" / "round_1" / "model.pt").exists()


def test_measurements_added_with_measured_are_the_next_rounds_data_and_the_loop_goes_on(tiny_model, tmp_path,
                                                                                         monkeypatch):
    """The lab's loop without a simulator: the states to measure, measured (here by the formula,
    standing in for the plant, before f is taken away) and written with their xdot columns, are
    the first round's samples with --measured; that round's model file carries them, the round is
    verified, and the second round writes the next states to measure. f is never called."""
    model, certificate, _ = tiny_model
    system = coils.get_system("vanderpol")
    data_path = tmp_path / "data.npz"
    save_dataset(data_path, sample_dataset(system, 2000, 0))
    first = refine(str(model), tmp_path / "first", data=str(data_path), certificate_path=str(certificate),
                   required=["local_data"],
                   settings=replace(ONE_ROUND, data_only=True, measure=True), verify_settings=FAST, log=lambda line: None)
    needed_path = tmp_path / "first" / first["data_needed"]
    needed = np.loadtxt(needed_path, delimiter=",", skiprows=1)
    measured = coils.data.label(system, needed[:, :2], needed[:, 2:], "the plant")
    path = tmp_path / "measured.csv"
    header = open(needed_path).readline().strip() + ",xdot0,xdot1"
    np.savetxt(path, np.hstack([measured.x, measured.u, measured.xdot]), delimiter=",", header=header, comments="")

    def no_simulator(self, x, u):
        raise AssertionError("a refinement from measurements called the system's f")

    monkeypatch.setattr(coils.System, "f", no_simulator)
    again = refine(str(model), tmp_path / "again", data=str(data_path), measured=str(path),
                   certificate_path=str(certificate),
                   required=["local_data"], settings=replace(ONE_ROUND, rounds=2, data_only=True, measure=True),
                   verify_settings=FAST, log=lambda line: None)
    ingest = again["rounds"][1]
    assert ingest["samples_added"] == len(needed) and ingest["samples_total"] == 2000 + len(needed)
    round_model = load_checkpoint(str(tmp_path / "again" / ingest["model"]))
    recorded = load_dataset(tmp_path / "again" / "round_1" / "added.npz", system)
    np.testing.assert_array_equal(recorded.xdot, measured.xdot)
    assert round_model.dataset["n"] == 2000 + len(needed)
    assert again["data_needed"] is not None and again["data_needed"].endswith("round_2/needed_states.csv")
    assert again["best_round"] == 1  # same weights, more data: the model to continue from
    asked_again = np.loadtxt(tmp_path / "again" / again["data_needed"], delimiter=",", skiprows=1)
    repeated = {tuple(row) for row in asked_again} & {tuple(row) for row in needed}
    assert len(repeated) < len(asked_again) / 2  # the draws around the origin are new ones


def test_refinement_refuses_what_it_could_not_finish_before_writing_anything(tiny_model, tmp_path):
    """A system known only through its data without --measure (its f would be needed to label new
    samples), and --measured without --data-only or with zero rounds: one-line errors, no output."""
    model, certificate, _ = tiny_model
    measured_only = tmp_path / "plant.py"
    measured_only.write_text("import coils\nPLANT = coils.System(name='plant', formula='unknown', x_lb=(-1.3, -1.3), "
                             "x_ub=(1.3, 1.3), u_lim=(5.0,), lipschitz_bound=5.0)\n")
    data_path = tmp_path / "data.npz"
    save_dataset(data_path, sample_dataset(coils.get_system("vanderpol"), 500, 0))
    attempts = [dict(system=f"{measured_only}:PLANT", settings=replace(ONE_ROUND, data_only=True)),
                dict(measured=str(data_path), settings=ONE_ROUND),
                dict(measured=str(data_path), settings=replace(ONE_ROUND, data_only=True, rounds=0))]
    for number, attempt in enumerate(attempts):
        out = tmp_path / f"out{number}"
        with pytest.raises(InputError, match="--measure"):
            refine(str(model), out, data=str(data_path), certificate_path=str(certificate), required=["local_data"],
                   verify_settings=FAST, log=lambda line: None, **attempt)
        assert not out.exists()


def test_a_data_only_round_keeps_the_model_and_adds_samples_on_the_closed_loop(tiny_model, tmp_path):
    """--data-only: the round's model has the parent's weights, its record names the new samples,
    every new sample has u = u*(x) exactly and a label of the true f; half lie on sub-grids of the
    cells the local-data check left open, half at log-uniform radii around the excluded ball."""
    model, certificate, _ = tiny_model
    settings = replace(ONE_ROUND, data_only=True)
    result = refine(str(model), tmp_path / "out", certificate_path=str(certificate),
                    required=default_required(True, data_only=True), settings=settings, verify_settings=FAST,
                    log=lambda line: None)
    assert result["required"] == ["local_data"]
    record = result["rounds"][1]
    assert not record["fine_tuned"] and not record["reshaped"]
    parent, child = load_checkpoint(model), load_checkpoint(tmp_path / "out" / record["model"])
    for key, value in parent.model.state_dict().items():
        assert torch.equal(child.model.state_dict()[key], value), key
    data = load_dataset(tmp_path / "out" / "round_1" / "added.npz", parent.model.system)
    assert child.dataset["n"] == parent.dataset["n"] + len(data) and record["samples_added"] == len(data)
    with torch.no_grad():
        model64 = parent.model.double()
        np.testing.assert_array_equal(data.u, model64.u_star(torch.tensor(data.x)).numpy())
        np.testing.assert_allclose(data.xdot, parent.model.system.f(torch.tensor(data.x), torch.tensor(data.u)).numpy())
    cells = guiding_cells(Certificate.read(certificate, claim_of=registry.claim_of), ["local_data"])
    half = settings.samples_per_round // 2
    in_cells = np.all((data.x[None, :, :] >= cells[:, None, :2]) & (data.x[None, :, :] <= cells[:, None, 2:]), -1)
    assert in_cells[:, :len(data) - half].any(0).all()
    radii = np.linalg.norm(data.x[len(data) - half:], axis=1)
    assert radii.min() >= FAST.excluded_fraction * parent.model.system.half_width


def test_grid_in_cells_puts_a_regular_sub_grid_in_every_cell():
    """s^2 points per cell at the centres of its s x s sub-cells: no point of a cell is farther
    than its half-diagonal over s from one, and never more points than asked for."""
    cells = np.array([[0.0, 0.0, 1.0, 1.0], [1.0, 0.0, 1.5, 0.5]])
    states = grid_in_cells(cells, 20)  # s = 3: 9 per cell
    assert states.shape == (18, 2)
    rng = np.random.default_rng(0)
    for lo, hi in (cells[0, :2], cells[0, 2:]), (cells[1, :2], cells[1, 2:]):
        points = rng.uniform(lo, hi, (500, 2))
        nearest = np.min(np.linalg.norm(points[:, None] - states[None], axis=-1), axis=1)
        assert nearest.max() <= 0.5 * np.linalg.norm(hi - lo) / 3 + 1e-12
    assert len(grid_in_cells(np.repeat(cells, 10, axis=0), 7)) == 7  # fewer samples than cells: one each


def test_data_only_refinement_goes_on_while_data_cap_the_level(tiny_model):
    """A pass whose level is capped by cells that need data finishes a model refinement but not
    a data-only one."""
    _, certificate, _ = tiny_model
    document = json.loads(open(certificate).read())
    document["checks"]["local_data"]["status"] = "pass"
    document["checks"]["local_data"]["details"]["level_capped_by_data"] = True
    capped = Certificate.from_json(consistent(document), claim_of=registry.claim_of)
    assert finished(capped, ["local_data"], ONE_ROUND)
    assert not finished(capped, ["local_data"], replace(ONE_ROUND, data_only=True))
    document["checks"]["local_data"]["details"]["level_capped_by_data"] = False
    assert finished(Certificate.from_json(consistent(document), claim_of=registry.claim_of), ["local_data"], replace(ONE_ROUND, data_only=True))


def _forged_grid_pass(certificate, tmp_path):
    """The certificate with a passed grid check added (made consistent as coils-verify would)."""
    passed = json.loads(open(certificate).read())
    passed["checks"]["grid"] = {"status": "pass", "summary": "forged", "details": {}, "terms": {
        "certified_area_fraction": {"value": 0.1, "kind": "estimate", "method": "forged"}}}
    forged = tmp_path / "grid_passed.json"
    forged.write_text(json.dumps(consistent(passed)))
    return forged


@pytest.mark.slow
def test_once_the_grid_check_passes_a_round_reshapes_v_on_closed_loop_samples(tiny_model, tmp_path):
    """Given a certificate whose grid check passes, the round fine-tunes g_V alone, and half its
    samples have u = u*(x) exactly (the closed-loop samples V is reshaped on): half of those
    uniform over X, half around the excluded ball."""
    model, certificate, _ = tiny_model
    forged = _forged_grid_pass(certificate, tmp_path)
    settings = replace(ONE_ROUND, reshape_steps=5)
    result = refine(str(model), tmp_path / "out", certificate_path=str(forged), required=["grid", "local_data"],
                    settings=settings, verify_settings=FAST, log=lambda line: None)
    record = result["rounds"][1]
    assert record["reshaped"] is True and record["fine_tuned"] is False
    again = run_verification(str(tmp_path / "out" / record["model"]), settings=FAST, checks=["grid", "local_data"])
    reported = json.loads(open(tmp_path / "out" / record["certificate"]).read())
    assert _without_timings(json.loads(json.dumps(again))) == _without_timings(reported)
    parent, child = load_checkpoint(model).model, load_checkpoint(tmp_path / "out" / record["model"]).model
    for key, value in parent.state_dict().items():
        assert torch.equal(child.state_dict()[key], value) != key.startswith("g_v."), key
    data = load_dataset(tmp_path / "out" / "round_1" / "added.npz", parent.system)
    on_loop = slice(settings.samples_per_round // 2, None)
    with torch.no_grad():
        u_star = parent.double().u_star(torch.tensor(data.x[on_loop])).numpy()
    assert np.array_equal(data.u[on_loop], u_star)
    spread = data.x[on_loop][:settings.samples_per_round // 4]
    assert (spread.min(0) < np.array(parent.system.x_lb) + 0.2).all() and (spread.max(0) > np.array(parent.system.x_ub) - 0.2).all()
    near = np.linalg.norm(data.x[on_loop][settings.samples_per_round // 4:], axis=1)
    excluded = FAST.excluded_fraction * parent.system.half_width
    assert near.min() >= excluded and np.median(near) < np.sqrt(excluded * parent.system.half_width) * 1.5


def test_states_around_origin_are_log_uniform_in_radius_and_inside_x():
    system = coils.get_system("pendulum")  # X = [-4, 4]^2
    states = states_around_origin(system, 0.2, 20_000, np.random.default_rng(0))
    assert states.shape == (20_000, 2)
    assert np.all(states >= system.x_lb) and np.all(states <= system.x_ub)
    radii = np.linalg.norm(states, axis=1)
    assert radii.min() >= 0.2 and radii.max() <= 4.0 + 1e-12
    rings = np.histogram(np.log(radii), bins=4, range=(np.log(0.2), np.log(4.0)))[0]  # equal in log r
    assert np.all(np.abs(rings / len(radii) - 0.25) < 0.02)
    assert all(np.mean(np.sign(states[:, i]) > 0) == pytest.approx(0.5, abs=0.02) for i in range(2))


@pytest.mark.slow
def test_a_fine_tuning_round_that_leaves_the_grid_failing_is_followed_by_a_reshaping_round(tiny_model, tmp_path):
    model, certificate, _ = tiny_model
    failed = json.loads(open(certificate).read())
    failed["checks"]["grid"] = {"status": "fail", "summary": "forged", "terms": {
        "certified_area_fraction": {"value": 0.0, "kind": "estimate", "method": "forged"}},
                                "details": {"failing_cells": [], "unknown_cells": []}}
    forged = tmp_path / "grid_failed.json"
    forged.write_text(json.dumps(consistent(failed)))
    result = refine(str(model), tmp_path / "out", certificate_path=str(forged), required=["grid", "local_data"],
                    settings=replace(ONE_ROUND, rounds=2, reshape_steps=5), verify_settings=FAST,
                    log=lambda line: None)
    first, second = result["rounds"][1:]
    assert first["fine_tuned"] and not first["reshaped"] and first["grid"]["status"] != "pass"
    assert second["reshaped"] and not second["fine_tuned"]


def test_a_grid_pass_that_is_not_required_does_not_stop_fine_tuning(tiny_model, tmp_path):
    """Only a required grid check decides between fine-tuning and reshaping (the rounds verify
    only the required checks)."""
    model, certificate, _ = tiny_model
    forged = _forged_grid_pass(certificate, tmp_path)
    result = refine(str(model), tmp_path / "out", certificate_path=str(forged), required=["local_data"],
                    settings=replace(ONE_ROUND, reshape_steps=5), verify_settings=FAST, log=lambda line: None)
    record = result["rounds"][1]
    assert record["fine_tuned"] is True and record["reshaped"] is False


def test_the_exit_code_comes_from_checks_refine_ran_itself(tiny_model, tmp_path):
    """A certificate edited to claim a pass (statuses and verdict consistent, so it reads as a
    certificate) is only a hint: coils-refine verifies the model again and exits with what it
    found (3: local_data inconclusive), not 0."""
    model, certificate, document = tiny_model
    forged = json.loads(json.dumps(document))
    forged["checks"]["local_data"]["status"] = "pass"
    path = tmp_path / "forged.json"
    path.write_text(json.dumps(consistent(forged)))
    code = refine_cli.main([str(model), "--certificate", str(path), "--require", "local_data", "-o",
                            str(tmp_path / "out"), "--quiet"])
    assert code == 3


def test_measure_says_what_it_wrote(tiny_model, tmp_path, capsys):
    """--measure writes the states to measure and refine.json: the last line names them, never
    'nothing written'."""
    model, certificate, _ = tiny_model
    code = refine_cli.main([str(model), "--certificate", str(certificate), "--require", "local_data", "--data-only",
                            "--measure", "--rounds", "1", "--samples", "200", "-o", str(tmp_path / "out")])
    out = capsys.readouterr().out.strip().splitlines()
    assert code == 3 and (tmp_path / "out" / "round_1" / "needed_states.csv").is_file()
    assert "nothing written" not in out[-1] and "needed_states.csv" in out[-1], out[-1]


def test_a_comma_separated_require_gets_the_syntax_hint(tiny_model, tmp_path, capsys):
    model, _, _ = tiny_model
    assert refine_cli.main([str(model), "--require", "grid,local_data", "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--require grid local_data" in err[0]


def test_measurements_outside_x_times_u_are_counted_in_a_warning(tmp_path):
    """They stay in the data (nothing is dropped silently) but no check uses them: one line says
    how many, and the first one's row."""
    from workflows.refine._refine import _measurements
    path = tmp_path / "measured.csv"
    path.write_text("x0,x1,u0,xdot0,xdot1\n0.1,0.2,0.0,1,1\n0.1,0.2,9.0,1,1\n5.0,0.0,0.0,1,1\n")
    lines = []
    measured = _measurements(str(path), coils.get_system("vanderpol"), lines.append)
    assert len(measured) == 3 and len(lines) == 1
    assert "2 of the 3 measurements" in lines[0] and "row 1 of the data" in lines[0]


@pytest.mark.parametrize("status, capped, done", [
    ("pass", False, True), ("pass_under_assumptions", False, True), ("pass_under_assumptions", True, False),
    ("inconclusive", False, False), ("fail", False, False)])
def test_data_only_refinement_stops_at_a_pass_under_the_stated_assumptions(status, capped, done):
    """A system without f's formula can pass only under its stated assumptions, which no sample
    removes: the data-only loop stops there (it asked for states forever before), unless the
    level is still capped by cells that need data."""
    check = SimpleNamespace(status=Verdict(status), details={"level_capped_by_data": capped})
    certificate = SimpleNamespace(checks={"local_data": check})
    assert finished(certificate, ["local_data"], RefineSettings(data_only=True)) is done
