"""``coils-verify`` (verify.commands._verify.main, in-process): exit codes, bad-input messages, certificate.

Exit codes (docs/design.md section 7): 0 every required check passed; 1 a required check failed;
2 usage or input error (one clear line on stderr, no traceback); 3 inconclusive. The CLI's
budgets are shrunk by replacing ``verify.commands._verify.VerifySettings`` with a partial that keeps every
command-line option (r, solver, time budget, seed) and sets small box and cell counts.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import json
import pickle

import numpy as np
import pytest
import torch

import coils
import verify
from coils.data import Dataset, save_dataset
from coils.errors import InputError
from verify.commands import _verify as cli
from coils.files import file_sha256
from verify.certificate import SCHEMA_VERSION
from verify.bounds._data_terms import cell_centres
from verify.certificate._result import KINDS, STATUSES
from verify._settings import VerifySettings

N_DATA = 2000
FAST = functools.partial(VerifySettings, density_cells=128, max_boxes=800, fstar_max_boxes=512, samples=500,
                         r_candidates=4)


@pytest.fixture(autouse=True)
def fast_settings(monkeypatch):
    monkeypatch.setattr(cli, "VerifySettings", FAST)


def _tiny_vanderpol(seed=0):
    torch.manual_seed(seed)
    system = coils.get_system("vanderpol")
    return coils.CoILSModel(system, coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8)))


def _sampled_record(system, n=N_DATA, seed=0):
    return {"kind": "sampled", "seed": seed, "n": n, "digest": coils.sample_dataset(system, n, seed).digest}


@pytest.fixture
def vdp_model(tmp_path):
    """A tiny untrained vanderpol model file recording a sampled dataset of 2000 points."""
    model = _tiny_vanderpol()
    path = tmp_path / "vdp.pt"
    coils.save_checkpoint(path, model, train_config=None, dataset=_sampled_record(model.system), metrics={})
    return path


@pytest.fixture(scope="module")
def vdp_runs(tmp_path_factory):
    """Two identical runs of ``--checks model theorem2`` on the tiny vanderpol model (done once):
    (exit code, stdout, certificate) of each, and the model path."""
    folder = tmp_path_factory.mktemp("vdp_runs")
    model = _tiny_vanderpol()
    model_path = folder / "vdp.pt"
    coils.save_checkpoint(model_path, model, train_config=None, dataset=_sampled_record(model.system), metrics={})
    runs = []
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(cli, "VerifySettings", FAST)
        for name in ("a.json", "b.json"):
            stdout, stderr = io.StringIO(), io.StringIO()
            with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
                code = cli.main([str(model_path), "--checks", "model", "theorem2", "--json", str(folder / name)])
            runs.append((code, stdout.getvalue(), json.loads((folder / name).read_text())))
    return runs, model_path, folder


@pytest.fixture
def closed_form_files(tmp_path, write_decay_file, decay_data):
    """The closed-form case on disk: system file, zero-model file and the dense dataset."""
    spec = write_decay_file()
    system = coils.get_system(spec)
    model = coils.CoILSModel(system, coils.ModelConfig(alpha=2.0, eps_pd=0.5, hidden_f=(8, 8), hidden_u=(8, 8),
                                                       hidden_v=(8, 8)))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
    data = decay_data["dense"]()
    data_path = tmp_path / "decay_data.npz"
    save_dataset(data_path, data)
    model_path = tmp_path / "decay.pt"
    coils.save_checkpoint(model_path, model, train_config=None,
                          dataset={"kind": "file", "path": str(data_path), "digest": data.digest}, metrics={})
    return spec, model_path, data_path, data


def run(capsys, argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_usage_error(code, err, fragment):
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{err}"
    assert "Traceback" not in err
    assert lines[0].startswith("coils-verify: error:")
    assert fragment.lower() in lines[0].lower(), lines[0]


def load(path):
    return json.loads(path.read_text())


# --- exit codes 0, 1, 3 ---------------------------------------------------------------------------
def test_exit_1_when_theorem2_fails(vdp_runs):
    code, out, cert = vdp_runs[0][0]
    folder = vdp_runs[2]
    assert code == 1
    assert cert["verdict"] == "fail" and cert["checks"]["theorem2"]["status"] == "fail"
    assert cert["required"] == ["model", "theorem2"]
    assert "verdict: FAIL" in out and str(folder / "a.json") in out
    terms = cert["checks"]["theorem2"]["terms"]
    assert terms["lhs"]["value"] >= terms["rhs"]["value"]
    assert cert["dataset"]["n"] == N_DATA and cert["dataset"]["matches_training_data"] is True


def test_exit_0_for_the_closed_form(capsys, closed_form_files, tmp_path):
    spec, model_path, data_path, data = closed_form_files
    out_path = tmp_path / "decay.certificate.json"
    code, out, err = run(capsys, [model_path, "--system", spec, "--data", data_path, "--checks", "model", "theorem2",
                                  "--r", "0.9", "--quiet"])
    assert code == 0, out + err
    assert out == "" and err == ""  # --quiet
    cert = load(out_path)  # the default path: MODEL with suffix .certificate.json
    assert cert["verdict"] == "pass"
    assert all(cert["checks"][name]["status"] == "pass" for name in ("model", "theorem2"))
    assert cert["system"]["name"] == "decay" and cert["system"]["formula"] == "xdot = -x"
    assert cert["system"]["sound_bounds_of_f"] is True
    assert cert["model"]["sha256"] == file_sha256(model_path)
    assert cert["dataset"]["digest"] == data.digest and cert["dataset"]["matches_training_data"] is True
    assert cert["settings"]["r"] == 0.9 and cert["settings"]["density_cells"] == 128
    terms = cert["checks"]["theorem2"]["terms"]
    assert 0.0 <= terms["e"]["value"] <= 1e-13 and terms["lhs"]["value"] < terms["rhs"]["value"]
    assert terms["r_star"]["value"] <= 0.9


def test_the_claim_leads_and_ci_thresholds_gate_the_exit_code(capsys, closed_form_files, tmp_path, monkeypatch):
    """xdot = -x with V = eps_pd ||x||^2: the grid and stability checks prove asymptotic stability,
    which the first line says; --min-area above the certified share turns the pass into exit 1."""
    from verify.checks import _grid

    monkeypatch.setattr(_grid, "BASIN_STEP", 0.1)  # the simulated basin is an estimate: coarse is enough
    spec, model_path, _, _ = closed_form_files
    argv = [model_path, "--system", spec, "--checks", "grid", "stability", "--json", tmp_path / "c.json",
            "--workers", "1"]
    code, out, err = run(capsys, argv + ["--require-claim", "asymptotic"])
    assert code == 0, out + err
    assert out.splitlines()[0].startswith("claim: ASYMPTOTICALLY STABLE on ")
    cert = load(tmp_path / "c.json")
    assert cert["claim"]["level"] == "asymptotic" and cert["required"] == ["grid", "stability"]
    lower = cert["claim"]["area_fraction_lower"]
    code, out, _ = run(capsys, argv + ["--min-area", str(min(1.0, lower + 0.01))])
    assert code == 1 and "threshold not met: the certified share of X" in out
    code, _, err = run(capsys, argv + ["--min-area", "1.5"])
    assert_usage_error(code, err, "--min-area")


def test_exit_1_for_the_closed_form_with_sparse_data(capsys, closed_form_files, decay_data, tmp_path):
    spec, model_path, _, _ = closed_form_files
    sparse = tmp_path / "sparse.npz"
    save_dataset(sparse, decay_data["sparse"]())
    code, _, _ = run(capsys, [model_path, "--system", spec, "--data", sparse, "--checks", "theorem2", "--r", "0.9",
                              "--json", tmp_path / "c.json", "--quiet"])
    cert = load(tmp_path / "c.json")
    assert code == 1 and cert["verdict"] == "fail"
    assert cert["dataset"]["matches_training_data"] is False  # other data than recorded: allowed, but said


def test_exit_3_when_the_solver_fails(capsys, vdp_model, tmp_path):
    out_path = tmp_path / "cert.json"
    code, _, _ = run(capsys, [vdp_model, "--checks", "networks", "--lipsdp-solver", "NO_SUCH_SOLVER",
                              "--json", out_path, "--quiet"])
    cert = load(out_path)
    assert code == 3, "a forced solver failure must be inconclusive, never a pass"
    assert cert["verdict"] == "inconclusive" and cert["checks"]["networks"]["status"] == "inconclusive"
    terms = cert["checks"]["networks"]["terms"]
    for name in ("g_v", "g_u", "g_f"):
        assert terms[f"{name}_lipsdp"]["value"] is None
        assert terms[f"{name}_lipsdp"]["kind"] != "upper_bound"
        assert "NO_SUCH_SOLVER" in terms[f"{name}_lipsdp"]["method"]


def test_required_subset_gates_the_exit_code(capsys, vdp_model, tmp_path):
    out_path = tmp_path / "cert.json"
    code, _, _ = run(capsys, [vdp_model, "--checks", "model", "theorem2", "--require", "model",
                              "--json", out_path, "--quiet"])
    cert = load(out_path)
    assert cert["required"] == ["model"] and cert["checks"]["theorem2"]["status"] == "fail"
    assert code == verify.ExitCode.of(cert["checks"]["model"]["status"])


# --- the certificate ---------------------------------------------------------------------------------
def _json_number_or_marker(value):
    return value is None or isinstance(value, (int, float)) or value in ("inf", "-inf", "nan")


def test_certificate_schema(vdp_runs):
    _, _, cert = vdp_runs[0][0]
    vdp_model = vdp_runs[1]
    assert cert["schema_version"] == SCHEMA_VERSION
    assert cert["verdict"] in STATUSES
    for key in ("system", "model", "dataset", "checks", "settings", "timings", "required"):
        assert key in cert, key
    assert cert["system"]["name"] == "vanderpol" and cert["system"]["x_lb"] == [-1.3, -1.3]
    assert "zddot" in cert["system"]["formula"]
    assert cert["model"]["sha256"] == file_sha256(vdp_model)
    assert cert["model"]["config"]["hidden_f"] == [8, 8]
    assert cert["dataset"]["digest"] == coils.sample_dataset(coils.get_system("vanderpol"), N_DATA, 0).digest
    assert set(cert["checks"]) == {"model", "theorem2"}
    for check in cert["checks"].values():
        assert check["status"] in STATUSES and isinstance(check["summary"], str)
        assert check["terms"]
        for name, term in check["terms"].items():
            assert set(term) == {"value", "kind", "method"}, name
            assert term["kind"] in KINDS, (name, term["kind"])
            assert isinstance(term["method"], str) and term["method"], name
            assert _json_number_or_marker(term["value"]), (name, term["value"])
    t2 = cert["checks"]["theorem2"]["terms"]
    for name in ("L_f", "L_f_star", "delta", "M_r", "L_u"):
        assert t2[name]["kind"] == "upper_bound"
    refined = cert["checks"]["theorem2"]["details"]["bounds_refined"]  # e is bounded only where it can matter
    assert t2["e"]["kind"] == ("upper_bound" if refined else "estimate")
    assert t2["M_r_sampled"]["kind"] == "estimate" and t2["L_f_sampled"]["kind"] == "estimate"
    assert cert["settings"]["r"] == pytest.approx(0.13)
    assert {"python", "torch", "numpy"} <= set(cert["timings"]["versions"])  # run facts, with the seconds


def test_same_inputs_give_the_same_certificate(vdp_runs):
    (code_a, _, first), (code_b, _, second) = vdp_runs[0]
    first, second = dict(first), dict(second)
    assert set(first.pop("timings")) == set(second.pop("timings"))
    assert code_a == code_b and first == second


def test_an_existing_certificate_is_replaced(capsys, vdp_model, tmp_path):
    out_path = tmp_path / "cert.json"
    out_path.write_text(json.dumps({"schema_version": SCHEMA_VERSION, "verdict": "pass"}))
    code, _, _ = run(capsys, [vdp_model, "--checks", "model", "--json", out_path, "--quiet"])
    cert = load(out_path)
    assert set(cert["checks"]) == {"model"} and code == verify.ExitCode.of(cert["verdict"])


def test_force_overwrites_a_non_certificate(capsys, vdp_model, tmp_path):
    out_path = tmp_path / "notes.txt"
    out_path.write_text("precious\n")
    code, _, _ = run(capsys, [vdp_model, "--checks", "model", "--json", out_path, "--force", "--quiet"])
    cert = load(out_path)
    assert cert["schema_version"] == SCHEMA_VERSION and code == verify.ExitCode.of(cert["verdict"])


# --- exit code 2 -------------------------------------------------------------------------------------
def test_missing_model_file(capsys, tmp_path):
    code, _, err = run(capsys, [tmp_path / "absent.pt"])
    assert_usage_error(code, err, "not found")


def test_corrupt_model_file(capsys, tmp_path):
    path = tmp_path / "corrupt.pt"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    code, _, err = run(capsys, [path, "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, str(path))
    assert not (tmp_path / "c.json").exists()


def test_truncated_model_file(capsys, vdp_model, tmp_path):
    path = tmp_path / "truncated.pt"
    path.write_bytes(vdp_model.read_bytes()[:300])
    code, _, err = run(capsys, [path, "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, str(path))


class _RunsCode:
    """Unpickling this object would call exec(source)."""

    def __init__(self, source):
        self.source = source

    def __reduce__(self):
        return (exec, (self.source,))


@pytest.mark.parametrize("writer", ["torch", "pickle"])
def test_a_pickle_that_would_run_code_is_refused(capsys, tmp_path, writer):
    marker = tmp_path / "code_ran"
    payload = {"format": "coils-model", "format_version": 1,
               "state_dict": _RunsCode(f"open({str(marker)!r}, 'w').write('ran')")}
    path = tmp_path / "evil.pt"
    if writer == "torch":
        torch.save(payload, path)
    else:
        path.write_bytes(pickle.dumps(payload, protocol=2))
    code, _, err = run(capsys, [path, "--json", tmp_path / "c.json"])
    assert not marker.exists(), "loading the model file ran code from it"
    assert_usage_error(code, err, str(path))


def test_nan_weights(capsys, tmp_path):
    model = _tiny_vanderpol()
    with torch.no_grad():
        model.g_v.linears[0].weight[0, 0] = float("nan")
    path = tmp_path / "nan.pt"
    coils.save_checkpoint(path, model, train_config=None, dataset=_sampled_record(model.system), metrics={})
    code, _, err = run(capsys, [path, "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "NaN")


def test_unknown_system(capsys, vdp_model, tmp_path):
    code, _, err = run(capsys, [vdp_model, "--system", "no_such_system", "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "unknown system")


def test_system_of_another_shape(capsys, vdp_model, tmp_path):
    source = ("from coils import System\n"
              "THREE = System(name='three', formula='xdot = -x', x_lb=(-1, -1, -1), x_ub=(1, 1, 1), u_lim=(1.0, 1.0),\n"
              "               rhs=lambda x, u, m, p: [-x[0] + u[0], -x[1] + u[1], -x[2]])\n")
    (tmp_path / "three.py").write_text(source)
    code, _, err = run(capsys, [vdp_model, "--system", f"{tmp_path / 'three.py'}:THREE", "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "does not fit")


def _save_arrays(path, n, x_dim, u_dim, xdot_dim, seed=0):
    rng = np.random.default_rng(seed)
    np.savez(path, x=rng.uniform(-1, 1, (n, x_dim)), u=rng.uniform(-1, 1, (n, u_dim)),
             xdot=rng.uniform(-1, 1, (n, xdot_dim)))
    return path


def test_wrong_dimension_dataset(capsys, vdp_model, tmp_path):
    data = _save_arrays(tmp_path / "bad.npz", 50, 3, 1, 2)
    code, _, err = run(capsys, [vdp_model, "--data", data, "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "state dimension 3")


def test_dataset_of_another_systems_shape(capsys, vdp_model, tmp_path):
    data = _save_arrays(tmp_path / "three.npz", 50, 3, 2, 3)  # a 3-state, 2-input system's data
    code, _, err = run(capsys, [vdp_model, "--data", data, "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "dimension")


def test_dataset_with_nan(capsys, vdp_model, tmp_path):
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (20, 2))
    x[4, 1] = np.nan
    np.savez(tmp_path / "nan.npz", x=x, u=np.zeros((20, 1)), xdot=np.zeros((20, 2)))
    code, _, err = run(capsys, [vdp_model, "--data", tmp_path / "nan.npz", "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "NaN")


def test_missing_dataset_file(capsys, vdp_model, tmp_path):
    code, _, err = run(capsys, [vdp_model, "--data", tmp_path / "absent.npz", "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "not found")


def test_dataset_that_does_not_match_the_model(capsys, tmp_path):
    model = _tiny_vanderpol()
    record = {**_sampled_record(model.system), "digest": "0" * 64}
    path = tmp_path / "mismatch.pt"
    coils.save_checkpoint(path, model, train_config=None, dataset=record, metrics={})
    code, _, err = run(capsys, [path, "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "does not match")
    assert not (tmp_path / "c.json").exists()


def test_recorded_dataset_file_changed_since_training(capsys, tmp_path):
    model = _tiny_vanderpol()
    data = coils.sample_dataset(model.system, 200, 1)
    data_path = tmp_path / "train.npz"
    save_dataset(data_path, data)
    path = tmp_path / "m.pt"
    coils.save_checkpoint(path, model, train_config=None,
                          dataset={"kind": "file", "path": str(data_path), "digest": data.digest}, metrics={})
    save_dataset(data_path, Dataset(data.x, data.u, data.xdot + 1e-9))  # edited after training
    code, _, err = run(capsys, [path, "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "does not match")


@pytest.mark.parametrize("content", ["precious notes\n", '{"not": "a certificate"}\n'], ids=["text", "json"])
def test_existing_non_certificate_output_is_kept(capsys, vdp_model, tmp_path, content):
    out_path = tmp_path / "keep.json"
    out_path.write_text(content)
    code, _, err = run(capsys, [vdp_model, "--json", out_path])
    assert_usage_error(code, err, "not a CoILS certificate")
    assert out_path.read_text() == content


def test_output_path_is_a_directory(capsys, vdp_model, tmp_path):
    code, _, err = run(capsys, [vdp_model, "--json", tmp_path])
    assert_usage_error(code, err, "directory")


@pytest.mark.parametrize("r", ["1.3", "5", "0", "-0.1", "nan", "inf"])
def test_bad_radius(capsys, vdp_model, tmp_path, r):
    code, _, err = run(capsys, [vdp_model, "--r", r, "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "--r")
    assert not (tmp_path / "c.json").exists()


@pytest.mark.parametrize("workers", ["0", "-1", "two", "1.5"])
def test_bad_workers(capsys, vdp_model, tmp_path, workers):
    code, _, err = run(capsys, [vdp_model, "--workers", workers, "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "--workers")
    assert not (tmp_path / "c.json").exists()


@pytest.mark.parametrize("fraction", ["0", "1", "-0.05", "nan"])
def test_bad_excluded_fraction(capsys, vdp_model, tmp_path, fraction):
    code, _, err = run(capsys, [vdp_model, "--excluded-fraction", fraction, "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "--excluded-fraction")
    assert not (tmp_path / "c.json").exists()


def test_an_excluded_fraction_whose_ball_has_radius_0_is_refused():
    """A ball of radius 0 would let the stability check say that E contains it (the origin)."""
    from types import SimpleNamespace

    from verify._certify import _checks_asked

    system = SimpleNamespace(half_width=0.4, has_component_form=True)
    with pytest.raises(InputError, match="radius 0"):
        _checks_asked(system, VerifySettings(excluded_fraction=5e-324), ["model"], None)  # 5e-324 x 0.4 is 0
    assert _checks_asked(system, VerifySettings(excluded_fraction=1e-300), ["model"], None)[1] == ["model"]


def test_excluded_fraction_sets_the_excluded_ball(capsys, vdp_model, tmp_path):
    code, _, _ = run(capsys, [vdp_model, "--checks", "grid", "--excluded-fraction", "0.1", "--json", tmp_path / "c.json",
                              "--quiet"])
    certificate = json.loads((tmp_path / "c.json").read_text())
    assert certificate["settings"]["excluded_fraction"] == 0.1
    assert certificate["checks"]["grid"]["terms"]["excluded_radius"]["value"] == pytest.approx(0.13)


def test_required_check_not_run(capsys, vdp_model, tmp_path):
    code, _, err = run(capsys, [vdp_model, "--checks", "model", "--require", "theorem2", "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "not run")




def test_non_numeric_radius(capsys, vdp_model):
    code, _, err = run(capsys, [vdp_model, "--r", "abc"])
    assert_usage_error(code, err, "--r")


def test_unknown_check_name(capsys, vdp_model):
    code, _, err = run(capsys, [vdp_model, "--checks", "everything"])
    assert_usage_error(code, err, "everything")


def test_argparse_errors_still_exit_2_without_traceback(capsys, vdp_model):
    for argv in ([vdp_model, "--r", "abc"], [vdp_model, "--checks", "everything"], []):
        code, _, err = run(capsys, argv)
        assert code == 2 and "Traceback" not in err and "error:" in err


def test_theorem2_alone_does_not_pass_without_the_floor(capsys, tmp_path, write_ring_file, make_ring_model):
    spec = write_ring_file()
    system = coils.get_system(spec)
    data_path = tmp_path / "ring.npz"
    x, _ = cell_centres(np.array([-1.0, -1.0]), np.array([1.0, 1.0]), 128)
    with torch.no_grad():
        xdot = system.f(torch.tensor(x), torch.zeros(len(x), 1, dtype=torch.float64)).numpy()
    data = Dataset(x, np.zeros((len(x), 1)), xdot)
    save_dataset(data_path, data)
    model_path = tmp_path / "ring.pt"
    coils.save_checkpoint(model_path, make_ring_model(system, torch.float32), train_config=None,
                          dataset={"kind": "file", "path": str(data_path), "digest": data.digest}, metrics={})
    out_path = tmp_path / "ring.json"
    code, _, _ = run(capsys, [model_path, "--system", spec, "--data", data_path, "--checks", "theorem2", "--r", "0.35",
                              "--json", out_path, "--quiet"])
    cert = load(out_path)
    assert code != 0 and cert["verdict"] != "pass", cert["checks"]["theorem2"]["summary"]


# --- certificates with infinite or missing terms -------------------------------------------------

_BLACK_BOX_SOURCE = (
    "from coils import System\n"
    "BB = System(name='bb', formula='xdot = -x', x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),\n"
    "            torch_f=lambda x, u: -x + 0 * u)\n")


def test_control_affine_model_gives_an_inconclusive_certificate(capsys, tmp_path):
    """Appendix A's bang-bang controller is discontinuous: delta, L_u and L_f* do not apply."""
    torch.manual_seed(0)
    system = coils.get_system("vanderpol")
    model = coils.CoILSModel(system, coils.ModelConfig(variant="control_affine", hidden_f=(8, 8), hidden_v=(8, 8)))
    path = tmp_path / "affine.pt"
    coils.save_checkpoint(path, model, train_config=None, dataset=_sampled_record(system, 500), metrics={})
    code, _, _ = run(capsys, [path, "--checks", "theorem2", "--json", tmp_path / "c.json", "--quiet"])
    cert = load(tmp_path / "c.json")
    assert code == 3 and cert["checks"]["theorem2"]["status"] == "inconclusive"
    assert cert["checks"]["theorem2"]["terms"]["L_f_star"]["value"] is None


def test_data_only_system_without_a_stated_bound_is_inconclusive(capsys, tmp_path):
    """A torch_f system with no lipschitz_bound: L_f is unknown, so Theorem 2 cannot be evaluated."""
    (tmp_path / "bb.py").write_text(_BLACK_BOX_SOURCE)
    system = coils.get_system(f"{tmp_path / 'bb.py'}:BB")
    model = coils.CoILSModel(system, coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8)))
    path = tmp_path / "bb.pt"
    coils.save_checkpoint(path, model, train_config=None, dataset=_sampled_record(system, 500), metrics={})
    code, _, _ = run(capsys, [path, "--system", f"{tmp_path / 'bb.py'}:BB", "--checks", "theorem2",
                              "--json", tmp_path / "c.json", "--quiet"])
    cert = load(tmp_path / "c.json")
    assert code == 3 and cert["checks"]["theorem2"]["terms"]["L_f"]["value"] is None


def test_a_model_file_never_imports_the_system_file_it_records(capsys, tmp_path):
    """Without --system, a model whose recorded system is a Python file exits 2 naming that file,
    and the file does not run (it would write a marker file)."""
    marker = tmp_path / "ran.txt"
    (tmp_path / "bb.py").write_text(_BLACK_BOX_SOURCE)
    model = coils.CoILSModel(coils.get_system(f"{tmp_path / 'bb.py'}:BB"),
                             coils.ModelConfig(hidden_f=(8,), hidden_u=(8,), hidden_v=(8,)))
    path = tmp_path / "bb.pt"
    coils.save_checkpoint(path, model, train_config=None, dataset={}, metrics={})
    (tmp_path / "bb.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n" + _BLACK_BOX_SOURCE)
    code, _, err = run(capsys, [path, "--checks", "model", "--json", tmp_path / "c.json", "--quiet"])
    assert code == 2 and not marker.exists() and str(tmp_path / "bb.py") in err
    assert len(err.strip().splitlines()) == 1


def test_data_outside_x_gives_infinite_delta_and_fails(capsys, vdp_model, tmp_path):
    """Valid dimensions, but no sample in X x U: delta = inf, the condition cannot hold."""
    rng = np.random.default_rng(0)
    x, u = rng.uniform(2, 3, (100, 2)), rng.uniform(-1, 1, (100, 1))
    system = coils.get_system("vanderpol")
    with torch.no_grad():
        xdot = system.f(torch.tensor(x), torch.tensor(u)).numpy()
    np.savez(tmp_path / "outside.npz", x=x, u=u, xdot=xdot)
    code, _, _ = run(capsys, [vdp_model, "--data", tmp_path / "outside.npz", "--checks", "theorem2",
                              "--json", tmp_path / "c.json", "--quiet"])
    cert = load(tmp_path / "c.json")
    assert code in (1, 3) and cert["verdict"] != "pass"
    assert cert["checks"]["theorem2"]["terms"]["delta"]["value"] == "inf"


def test_certificate_path_in_a_missing_directory(capsys, vdp_model, tmp_path):
    code, _, err = run(capsys, [vdp_model, "--checks", "model", "--json", tmp_path / "no" / "dir" / "c.json"])
    assert_usage_error(code, err, "no")


@pytest.mark.slow
def test_checks_on_a_dask_cluster_give_the_single_process_certificate(vdp_model):
    """workers=2 runs every check as a task on a local Dask cluster of two worker processes, each
    rebuilding the model from its payload; the certificate (timings aside, checks in the order
    asked) is the single-process one, and the progress bar names the checks still running."""
    from verify import _certify as run

    settings = FAST(local_max_cells=200, local_initial=8)
    checks = ["model", "local_data", "theorem2"]
    single = run.certify_file(str(vdp_model), settings=settings, checks=checks, workers=1)
    double = run.certify_file(str(vdp_model), settings=settings, checks=checks, workers=2, show_progress=True)
    assert "cluster_workers" not in single.to_json()["timings"]
    assert double.to_json()["timings"]["cluster_workers"] == 2
    assert list(double.checks) == checks
    single, double = ({k: v for k, v in c.to_json().items() if k != "timings"} for c in (single, double))
    assert double == single


def test_a_cluster_runs_the_longest_checks_first_and_only_what_a_fresh_process_rebuilds(vdp_model):
    from verify._cluster import remote_checks

    system = coils.get_system("vanderpol")
    checks = ["model", "networks", "theorem2", "grid", "stability", "local_data"]
    assert remote_checks(checks, system, 2, None) == ["networks", "theorem2", "grid", "local_data", "stability",
                                                      "model"]
    assert remote_checks(checks, system, 1, None) == []
    assert remote_checks(["grid"], system, 1, "tcp://127.0.0.1:1") == ["grid"]  # a scheduler given: its workers
    variant = dataclasses.replace(system, params={"mu": 2.0})  # the bundled spec would rebuild another system
    assert remote_checks(checks, variant, 2, None) == []
    assert remote_checks(["model", "stability"], system, 2, None) == []  # 5 s of checks: a cluster's start does not pay
    assert remote_checks(["model", "stability"], system, 2, "tcp://127.0.0.1:1") == ["stability", "model"]


def test_a_local_cluster_beside_another_says_nothing_of_a_port_in_use():
    """Two coils-verify at once: the second cluster's scheduler serves its HTTP routes on a free
    port instead of warning that 8787 is taken."""
    import socket
    import warnings

    from verify._cluster import cluster_client

    with contextlib.ExitStack() as stack:
        held = stack.enter_context(socket.socket())
        with contextlib.suppress(OSError):  # already held by another cluster: as good
            held.bind(("127.0.0.1", 8787))
            held.listen()
        caught = stack.enter_context(warnings.catch_warnings(record=True))
        warnings.simplefilter("always")
        with cluster_client(1, None) as client:
            assert client.submit(sum, [1, 2]).result() == 3
    assert not [w for w in caught if "already in use" in str(w.message)], [str(w.message) for w in caught]


def test_no_scheduler_at_the_address_is_a_usage_error(capsys, vdp_model, tmp_path, monkeypatch):
    from verify import _cluster

    monkeypatch.setattr(_cluster, "CONNECT_SECONDS", 1)
    code, _, err = run(capsys, [vdp_model, "--checks", "model", "--scheduler", "tcp://127.0.0.1:9",
                                "--json", tmp_path / "c.json"])
    assert_usage_error(code, err, "no Dask scheduler answers at tcp://127.0.0.1:9")
    assert not (tmp_path / "c.json").exists()


_POLE_SOURCE = """
import coils

def rhs(x, u, m, p):
    return [x[1], u[0] / (x[0] - 0.5)]

POLE = coils.System(name="pole", formula="x1' = x2; x2' = u / (x1 - 0.5)", x_lb=(-1, -1), x_ub=(1, 1),
                    u_lim=(1.0,), rhs=rhs)
"""


def test_a_pole_of_f_inside_x_is_inconclusive_in_one_line(capsys, tmp_path):
    """f has a pole at x1 = 0.5 inside X: the interval enclosure of the divisor meets 0, so the grid
    check cannot bound Vdot there. It ends inconclusive (exit 3) with the reason, no traceback."""
    (tmp_path / "pole.py").write_text(_POLE_SOURCE)
    spec = f"{tmp_path / 'pole.py'}:POLE"
    torch.manual_seed(0)
    model = coils.CoILSModel(coils.get_system(spec), coils.ModelConfig(hidden_f=(8,), hidden_u=(8,), hidden_v=(8,)))
    path = tmp_path / "pole.pt"
    coils.save_checkpoint(path, model, train_config=None, dataset={}, metrics={})
    code, out, err = run(capsys, [path, "--system", spec, "--checks", "grid", "--json", tmp_path / "c.json"])
    cert = load(tmp_path / "c.json")
    assert code == 3 and "Traceback" not in err
    assert cert["checks"]["grid"]["status"] == "inconclusive"
    assert "ZeroDivisionError" in cert["checks"]["grid"]["summary"]


def test_accept_assumptions_end_to_end(capsys, closed_form_files, tmp_path):
    """A system known only as a torch function with a stated L_f: Theorem 2 passes under that
    assumption; coils-verify exits 3 without --accept-assumptions, 0 with it, and the certificate
    and the terminal name the assumption."""
    spec, _, data_path, _ = closed_form_files
    source = tmp_path / "decay_data_only.py"
    source.write_text("from coils import System\n"
                      "DECAY = System(name='decay, data only', formula='unknown', x_lb=(-1, -1), x_ub=(1, 1),\n"
                      "               u_lim=(1.0,), torch_f=lambda x, u: -x + 0 * u, lipschitz_bound=1.0)\n")
    system = coils.get_system(f"{source}:DECAY")
    model = coils.CoILSModel(system, coils.ModelConfig(alpha=2.0, eps_pd=0.5, hidden_f=(8, 8), hidden_u=(8, 8),
                                                       hidden_v=(8, 8)))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
    model_path = tmp_path / "data_only.pt"
    coils.save_checkpoint(model_path, model, train_config=None, dataset={"kind": "file", "path": str(data_path)},
                          metrics={})
    argv = [model_path, "--system", f"{source}:DECAY", "--data", data_path, "--checks", "model", "theorem2",
            "--r", "0.9", "--require", "model", "theorem2"]
    code, out, _ = run(capsys, argv + ["--json", tmp_path / "stated.json"])
    cert = load(tmp_path / "stated.json")
    assert code == 3 and cert["verdict"] == "pass_under_assumptions"
    assert cert["checks"]["theorem2"]["terms"]["L_f"]["kind"] == "assumption"
    assert "under assumptions" in out.lower() or "pass_under_assumptions" in out
    code, _, _ = run(capsys, argv + ["--json", tmp_path / "accepted.json", "--accept-assumptions"])
    assert code == 0 and load(tmp_path / "accepted.json")["verdict"] == "pass_under_assumptions"


# --- what a first user met (issue 27, item 8) ----------------------------------------------------
def _closed_form_model_check(closed_form_files, tmp_path, *extra):
    spec, model_path, _, _ = closed_form_files
    return [model_path, "--system", spec, "--checks", "model", "--r", "0.9", "--json", tmp_path / "c.json", *extra]


def test_an_unmet_threshold_is_in_the_certificate_the_report_and_the_exit_code(capsys, closed_form_files, tmp_path):
    """--require-claim with only the model check run: the required checks pass, the claim is
    none, so the run exits 1; the certificate records the thresholds, their outcome, the exit
    code 1 and the verdict fail (its checks' verdict pass), reads back valid, and the report
    says exit code 1."""
    from verify import checks as registry
    from verify.certificate import Certificate, CertificateError

    argv = _closed_form_model_check(closed_form_files, tmp_path, "--require-claim", "practical", "--min-area", "0.5",
                                    "--report", tmp_path / "c.html")
    code, out, err = run(capsys, argv)
    assert code == 1, out + err
    cert = load(tmp_path / "c.json")
    assert cert["verdict"] == "fail" and cert["exit_code"] == 1
    thresholds = cert["thresholds"]
    assert thresholds["verdict_of_checks"] == "pass" and thresholds["met"] is False
    assert thresholds["require_claim"] == "practical" and thresholds["min_area"] == 0.5
    assert thresholds["required_checks"] == ["model"] and thresholds["accept_assumptions"] is False
    assert len(thresholds["unmet"]) == 2
    assert Certificate.read(tmp_path / "c.json", claim_of=registry.claim_of).exit_code() == 1  # validates on reading
    assert "Exit code of <code>coils-verify</code>: 1" in (tmp_path / "c.html").read_text()
    assert "verdict: FAIL" in out and "exit code: 1" in out
    tampered = {**cert, "verdict": "pass"}
    with pytest.raises(CertificateError):
        Certificate.from_json(tampered, claim_of=registry.claim_of)
    # without thresholds the same run passes, and says so
    code, _, _ = run(capsys, _closed_form_model_check(closed_form_files, tmp_path, "--quiet"))
    cert = load(tmp_path / "c.json")
    assert code == 0 and cert["verdict"] == "pass" and cert["exit_code"] == 0 and cert["thresholds"]["met"]


def test_quiet_prints_one_line_on_stderr_when_the_exit_is_not_0(capsys, closed_form_files, tmp_path):
    code, out, err = run(capsys, _closed_form_model_check(closed_form_files, tmp_path, "--require-claim", "practical",
                                                          "--quiet"))
    assert code == 1 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("coils-verify: exit 1") and "threshold not met" in lines[0]


def test_a_replaced_certificate_is_said_and_its_stale_proof_files_go(capsys, closed_form_files, tmp_path):
    """A quick run over a certificate that had a grid proof: one line says so, the proof file
    of the old certificate is removed, files of other certificates stay."""
    old = {"schema_version": SCHEMA_VERSION, "verdict": "pass", "checks": {"grid": {}, "model": {}}}
    (tmp_path / "c.json").write_text(json.dumps(old))
    stale = tmp_path / "c.grid.proof.npy"
    stale.write_bytes(b"old proof")
    others = [tmp_path / "c.certificate.grid.proof.npy", tmp_path / "cx.grid.proof.npy", tmp_path / "c.notes.txt"]
    for other in others:
        other.write_bytes(b"keep")
    code, out, _ = run(capsys, _closed_form_model_check(closed_form_files, tmp_path))
    assert code == 0
    replaced = [line for line in out.splitlines() if line.startswith("replaced the certificate")]
    assert len(replaced) == 1 and "grid" in replaced[0] and stale.name in replaced[0]
    assert not stale.exists() and all(other.exists() for other in others)
    code, out, _ = run(capsys, _closed_form_model_check(closed_form_files, tmp_path))
    assert "replaced the certificate" in out and "proof file" not in out


def test_a_first_certificate_is_not_said_to_replace_anything(capsys, closed_form_files, tmp_path):
    code, out, _ = run(capsys, _closed_form_model_check(closed_form_files, tmp_path))
    assert code == 0 and "replaced" not in out


def test_the_users_system_file_is_recorded_relative_never_absolute(capsys, closed_form_files, tmp_path):
    """--system given as an absolute PATH:NAME: the certificate and the report name the file
    relative to the certificate's folder; no absolute path of this machine appears."""
    sub = tmp_path / "out"
    sub.mkdir()
    spec, model_path, _, _ = closed_form_files
    code, out, err = run(capsys, [model_path, "--system", spec, "--checks", "model", "--r", "0.9",
                                  "--json", sub / "c.json", "--report", sub / "c.html", "--quiet"])
    assert code == 0, out + err
    cert = load(sub / "c.json")
    assert cert["system"]["spec"] == {"kind": "file", "path": "../decay.py", "object": "DECAY"}
    assert cert["system"]["model_spec"]["path"] == "../decay.py"
    assert str(tmp_path) not in (sub / "c.json").read_text()
    assert str(tmp_path) not in (sub / "c.html").read_text()


_VARIANT_SOURCE = """
import dataclasses
import coils

base = coils.get_system("vanderpol")
VDP = dataclasses.replace(base, params={"mu": 2.0})
"""


def test_a_model_verified_against_another_plant_gets_a_notice(capsys, vdp_model, tmp_path):
    """The vanderpol model against a variant of the same shape with another mu: one notice on
    stderr, and the certificate's system record says what differs."""
    (tmp_path / "variant.py").write_text(_VARIANT_SOURCE)
    code, out, err = run(capsys, [vdp_model, "--system", f"{tmp_path / 'variant.py'}:VDP", "--checks", "model",
                                  "--json", tmp_path / "c.json"])
    notices = [line for line in err.splitlines() if line.startswith("notice:")]
    assert len(notices) == 1 and "parameters" in notices[0] and "vanderpol" in notices[0], err
    cert = load(tmp_path / "c.json")
    assert cert["system"]["matches_model"] is False and cert["system"]["differs_from_model"] == ["parameters"]
    assert cert["system"]["model_spec"] == {"kind": "bundled", "name": "vanderpol"}
    code, out, err = run(capsys, [vdp_model, "--checks", "model", "--json", tmp_path / "c.json"])
    assert "notice:" not in err and load(tmp_path / "c.json")["system"]["matches_model"] is True


def test_a_comma_separated_check_list_gets_the_syntax_hint(capsys, vdp_model):
    code, _, err = run(capsys, [vdp_model, "--checks", "model,grid"])
    assert_usage_error(code, err, "--checks model grid")
    code, _, err = run(capsys, [vdp_model, "--checks", "model", "--require", "model,grid"])
    assert_usage_error(code, err, "--require model grid")
    code, _, err = run(capsys, [vdp_model, "--checks", "modle"])
    assert_usage_error(code, err, "invalid choice: 'modle'")


def test_a_system_file_without_its_object_name_gets_the_syntax_hint(capsys, vdp_model, tmp_path):
    """--system file.py: the hint names PATH:NAME and the System objects the file defines (read
    from its syntax, never run: the file would write a marker)."""
    marker = tmp_path / "ran.txt"
    source = f"open({str(marker)!r}, 'w').write('ran')\n" + _VARIANT_SOURCE + "\nOTHER: coils.System = coils.System(" \
             "name='o', formula='', x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,))\n"
    (tmp_path / "variant.py").write_text(source)
    for given in (tmp_path / "variant.py", f"{tmp_path / 'variant.py'}:"):
        code, _, err = run(capsys, [vdp_model, "--system", given, "--checks", "model"])
        assert_usage_error(code, err, f"{tmp_path / 'variant.py'}:NAME")
        assert "OTHER" in err and not marker.exists()
    code, _, err = run(capsys, [vdp_model, "--system", tmp_path / "none.py", "--checks", "model"])
    assert_usage_error(code, err, "system file not found")


def test_a_dataset_without_its_xdot_columns_says_they_are_missing(capsys, vdp_model, tmp_path):
    rng = np.random.default_rng(0)
    table = np.hstack([rng.uniform(-1, 1, (50, 2)), rng.uniform(-1, 1, (50, 1))])
    (tmp_path / "d.csv").write_text("x0,x1,u0\n" + "\n".join(",".join(map(repr, row)) for row in table) + "\n")
    code, _, err = run(capsys, [vdp_model, "--data", tmp_path / "d.csv", "--checks", "theorem2"])
    assert_usage_error(code, err, "xdot columns are missing")


def test_re_rendering_a_report_from_a_model_file_says_it_expects_a_certificate_json(capsys, vdp_model, tmp_path):
    from verify.commands import _report

    code = _report.main([str(vdp_model), str(vdp_model), "-o", str(tmp_path / "r.html")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "is not a certificate JSON file" in err[0] and "codec" not in err[0]
