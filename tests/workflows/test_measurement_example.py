"""docs/measurement-loop.md: its plant states true bounds, its rig writes what the loader reads,
and its commands are valid command lines of the toolkit (the loop itself is measured in the doc)."""
from __future__ import annotations

import csv
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import coils
from checker._cli import _parser as check_parser
from coils.cli import _parser as train_parser
from coils.data import load_dataset
from verify._settings import VerifySettings
from verify.bounds._lipschitz import true_system_lipschitz
from workflows.refine._cli import _parser as refine_parser

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "docs" / "examples" / "bench"
DOC = ROOT / "docs" / "measurement-loop.md"


def _plant() -> coils.System:
    return coils.get_system(f"{EXAMPLE / 'plant.py'}:PLANT")


def test_the_plant_is_known_only_through_data_and_states_bounds_that_hold():
    """The stated L_f is above the sound bound of the rig's Van der Pol oscillator on X x U, and
    the plant has X and U of that oscillator: the example's assumption is true."""
    plant, oscillator = _plant(), coils.get_system("vanderpol")
    assert plant.rhs is None and plant.torch_f is None and not plant.simulates
    assert (plant.x_lb, plant.x_ub, plant.u_lim) == (oscillator.x_lb, oscillator.x_ub, oscillator.u_lim)
    assert true_system_lipschitz(oscillator, VerifySettings()).bound.value <= plant.lipschitz_bound


def _rig(*args: str, cwd: Path) -> None:
    subprocess.run([sys.executable, str(EXAMPLE / "rig.py"), *args], cwd=cwd, check=True, capture_output=True)


def test_the_rig_measures_within_the_stated_noise_where_it_is_asked(tmp_path):
    _rig("--random", "300", "first.csv", cwd=tmp_path)
    first = load_dataset(tmp_path / "first.csv", _plant())
    oscillator = coils.get_system("vanderpol")
    with torch.no_grad():
        exact = oscillator.f(torch.tensor(first.x), torch.tensor(first.u)).numpy()
    error = np.linalg.norm(first.xdot - exact, axis=1)
    assert len(first) == 300 and np.all(error < _plant().label_noise) and error.max() > 1e-4
    states = first.x[:5], first.u[:5]
    with open(tmp_path / "needed_states.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["x0", "x1", "u0"])
        writer.writerows(np.hstack(states).tolist())
    _rig("needed_states.csv", "measured.csv", "--seed", "1", cwd=tmp_path)
    measured = load_dataset(tmp_path / "measured.csv", _plant())
    np.testing.assert_array_equal(measured.x, states[0])
    np.testing.assert_array_equal(measured.u, states[1])


def _commands() -> list[list[str]]:
    (block,) = re.findall(r"```bash\n(.*?)```", DOC.read_text(), flags=re.S)
    lines = block.replace("\\\n", " ").splitlines()
    return [shlex.split(line.split("#")[0]) for line in lines if line.strip()]


@pytest.mark.parametrize("program, parser", [("coils-train", train_parser), ("coils-refine", refine_parser),
                                             ("coils-check", check_parser)])
def test_the_documented_commands_are_valid_command_lines(program, parser):
    """Every command of the doc parses with its program's own parser, each names the example's
    plant, and each measurement feeds the next refinement step."""
    commands = [argv for argv in _commands() if argv[0] == program]
    assert commands
    for argv in commands:
        args = parser().parse_args(argv[1:])
        assert args.system == "plant.py:PLANT"
    rigs = [argv[2] for argv in _commands() if argv[:2] == ["python", "rig.py"] and argv[2] != "--random"]
    measured = [argv[argv.index("--measured") + 1] for argv in _commands() if "--measured" in argv]
    assert measured == [f"measured{k}.csv" for k in range(1, len(rigs) + 1)]
