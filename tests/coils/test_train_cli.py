"""coils-train on the command line: what it writes, and its one-line errors (exit code 2)."""
from __future__ import annotations

import numpy as np
import pytest

from coils.checkpoint import load_checkpoint
from coils.data import load_dataset
from coils.cli import main

TINY = ["--n-samples", "300", "--batch-size", "100", "--quiet"]


def _one_line_error(capsys, code: int) -> str:
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and err.startswith("coils-train: error:"), err
    assert "Traceback" not in err
    return err


@pytest.mark.slow
def test_no_compile_is_recorded_and_the_model_is_written(tmp_path, capsys):
    out, saved = tmp_path / "m.pt", tmp_path / "d.npz"
    assert main(["--epochs", "0", "--no-compile", "-o", str(out), "--save-data", str(saved), *TINY]) == 0
    checkpoint = load_checkpoint(out)
    assert checkpoint.train_config.compile is False and checkpoint.train_config.epochs == 0
    assert checkpoint.dataset["n"] == 300 and "true_convergence_fraction" in checkpoint.metrics
    assert load_dataset(saved, checkpoint.model.system).digest == checkpoint.dataset["digest"]
    assert "wrote" in capsys.readouterr().out


def test_refuses_to_overwrite_a_file_that_is_not_a_model(tmp_path, capsys):
    out = tmp_path / "notes.pt"
    out.write_text("my notes")
    err = _one_line_error(capsys, main(["--epochs", "0", "-o", str(out), *TINY]))
    assert "not overwriting" in err and out.read_text() == "my notes"


@pytest.mark.parametrize("name", ["notes.txt", "data.npz", "no-suffix"])
def test_save_data_never_replaces_another_file(tmp_path, capsys, name):
    """--save-data refuses a name without .npz (numpy would append it) and any existing file
    that is not a dataset archive, before training."""
    target = tmp_path / name
    target.write_text("my notes")
    err = _one_line_error(capsys, main(["--epochs", "0", "--save-data", str(target), "-o", str(tmp_path / "m.pt"),
                                        *TINY]))
    assert ("not overwriting" in err or ".npz" in err) and target.read_text() == "my notes"
    assert not (tmp_path / "m.pt").exists()


@pytest.mark.parametrize("problem", ["nan", "columns", "missing"])
def test_bad_data_is_one_line_and_writes_nothing(tmp_path, capsys, problem):
    data = tmp_path / "data.npz"
    x, u, xdot = np.zeros((20, 2)), np.zeros((20, 1)), np.zeros((20, 2))
    if problem == "nan":
        xdot[3, 1] = np.nan
    if problem == "columns":
        x = np.zeros((20, 3))
    if problem != "missing":
        np.savez(data, x=x, u=u, xdot=xdot)
    out = tmp_path / "m.pt"
    _one_line_error(capsys, main(["--data", str(data), "-o", str(out), *TINY]))
    assert not out.exists()


@pytest.mark.parametrize("argv", [["--system", "no-such-system"], ["--epochs", "-1"], ["-o", "missing/m.pt"],
                                  ["--batch-size", "x"], ["--local-radius", "0.01"], ["--local-attack-steps", "-2"]])
def test_bad_arguments_are_one_line(tmp_path, capsys, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    try:
        code = main([*argv, *TINY])
    except SystemExit as exit_:  # argparse's own usage errors
        code = exit_.code
    _one_line_error(capsys, code)
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_labels_that_are_not_the_systems_say_so_and_training_goes_on(tmp_path, capsys):
    """Another plant's data (Van der Pol's states and inputs, labels scaled by 1.1) given for
    Van der Pol: one warning line naming the mismatch, and the model is still written."""
    import coils

    system = coils.get_system("vanderpol")
    data = coils.sample_dataset(system, 300, 0)
    path = tmp_path / "other.npz"
    np.savez(path, x=data.x, u=data.u, xdot=1.1 * data.xdot)
    out = tmp_path / "m.pt"
    assert main(["--data", str(path), "--epochs", "0", "--no-compile", "-o", str(out), *TINY]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("coils-train: warning: the labels differ from system vanderpol's formula")
    assert out.exists()
    np.savez(path, x=data.x, u=data.u, xdot=data.xdot)  # its own labels: no warning
    assert main(["--data", str(path), "--epochs", "0", "--no-compile", "-o", str(out), *TINY]) == 0
    assert "warning" not in capsys.readouterr().err


@pytest.mark.slow
def test_a_system_no_controller_can_stabilize_exits_4_with_one_line(tmp_path, capsys):
    """xdot = x with an input that enters nowhere: after training, the true closed loop's
    linearization at the origin is x' = x (abscissa +1): one line on stderr says so, the model
    file is still written and records the abscissas, and the exit code is 4."""
    source = tmp_path / "plant.py"
    source.write_text("import coils\n"
                      "PLANT = coils.System(name='plant', formula='xdot = x', u_lim=(1.0,), x_lb=(-1.0, -1.0),\n"
                      "                     x_ub=(1.0, 1.0), rhs=lambda x, u, m, p: [x[0] + 0 * u[0], x[1]])\n")
    out = tmp_path / "m.pt"
    assert main(["--system", f"{source}:PLANT", "--epochs", "1", "--no-compile", "-o", str(out), *TINY]) == 4
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("coils-train: warning: the true closed loop's linearization at the "
                                               "origin is not Hurwitz (largest real part of its eigenvalues +1 >= 0")
    assert "linearization at the origin" in captured.out and "true closed loop +1" in captured.out
    lin = load_checkpoint(out, system=f"{source}:PLANT").metrics["linearization"]
    assert lin["true"] == pytest.approx(1.0) and lin["hurwitz"] is False


@pytest.mark.parametrize("lin, trained, code, says", [
    ({"hurwitz": False, "decides": "true", "true": 1.5}, True, 4, "true closed loop's linearization"),
    ({"hurwitz": False, "decides": "data", "data": 0.25}, True, 0, "the data's local linear model"),
    ({"hurwitz": False, "decides": "true", "true": 1.5}, False, 0, None),  # --epochs 0: not expected to
    ({"hurwitz": True, "decides": "true", "true": -1.0}, True, 0, None),
    ({"hurwitz": None, "decides": None}, True, 0, None),
])
def test_the_not_hurwitz_line_and_exit_code(capsys, lin, trained, code, says):
    """Exit code 4 only where the true closed loop decides; the data's rough estimate only warns."""
    from coils.cli import _not_stabilizing

    assert _not_stabilizing(lin, trained) == code
    err = capsys.readouterr().err.strip()
    if says is None:
        assert err == ""
    else:
        assert len(err.splitlines()) == 1 and err.startswith("coils-train: warning: ") and says in err
        assert f"{lin[lin['decides']]:+.3g} >= 0" in err and "a practical one still may" in err
