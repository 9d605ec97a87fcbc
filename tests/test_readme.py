"""The README's examples work as written."""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import coils

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def _blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", README.read_text(), flags=re.S)


def _quick_start_commands() -> list[list[str]]:
    """The main job of the quick start: the first bash block, without its install step."""
    first = _blocks("bash")[0].strip()
    steps = [s.strip() for s in first.split("&&")]
    assert steps[0].startswith("pip install"), "the quick start must begin by installing"
    return [shlex.split(s) for s in steps[1:]]


def _console(argv: list[str]) -> list[str]:
    """Run a console script of this package from the working tree (no install needed)."""
    modules = {"coils-train": "coils.cli", "coils-verify": "verify.commands._verify", "coils-figures": "coils.figures_cli"}
    return [sys.executable, "-c", f"import sys; from {modules[argv[0]]} import main; sys.exit(main(sys.argv[1:]))",
            *argv[1:]]


def test_user_system_example_trains_and_has_sound_bounds(tmp_path):
    (source,) = [b for b in _blocks("python") if "coils.System(" in b]
    path = tmp_path / "my_system.py"
    path.write_text(source)
    system = coils.get_system(f"{path}:SYSTEM")
    assert system.has_component_form and system.state_dim == 2
    x = torch.tensor([[0.5, -1.0]], dtype=torch.float64)
    u = torch.tensor([[1.0]], dtype=torch.float64)
    expected = [-1.0, -2.0 * torch.sin(torch.tensor(0.5)).item() - 0.1 * -1.0 + 1.0]
    assert system.f(x, u)[0].tolist() == pytest.approx(expected)
    data = coils.sample_dataset(system, 200, 0)
    result = coils.train(system, data, coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8)),
                         coils.TrainConfig(epochs=1, n_samples=200, batch_size=50))
    assert result.metrics["validation"]["n"] == 20


@pytest.mark.slow
def test_untrained_model_command(tmp_path):
    (line,) = [l for b in _blocks("bash") for l in b.splitlines() if "--epochs 0" in l]
    argv = shlex.split(line.split("#")[0])
    done = subprocess.run(_console(argv + ["--n-samples", "500", "--quiet"]), cwd=tmp_path,
                          capture_output=True, text=True, timeout=300, env=ENV)
    assert done.returncode == 0, done.stderr
    assert coils.load_model(tmp_path / "untrained.pt").system.name == "vanderpol"


@pytest.mark.slow
def test_quick_start_main_job(tmp_path):
    """Exactly the README's main job: train with the defaults, then verify (minutes)."""
    for argv in _quick_start_commands():
        done = subprocess.run(_console(argv), cwd=tmp_path, capture_output=True, text=True, timeout=3600, env=ENV)
        assert done.returncode == 0, done.stdout + done.stderr  # as the README says: exit 0 on Van der Pol
    assert (tmp_path / "model.pt").is_file() and (tmp_path / "model.certificate.json").is_file()
    assert done.stdout.startswith("claim: ASYMPTOTICALLY STABLE"), done.stdout


@pytest.mark.slow
def test_python_example_certifies_the_bundled_model():
    """The README's Python block, run as written from the repository's root."""
    (source,) = [b for b in _blocks("python") if "verify.certify(" in b]
    done = subprocess.run([sys.executable, "-c", source], cwd=ROOT, capture_output=True, text=True, timeout=900,
                          env=ENV)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("ASYMPTOTICALLY STABLE"), done.stdout
