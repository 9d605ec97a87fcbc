"""coils-check replays a grid proof on its own, and catches every tampering: the proof edited,
a cell removed, the level raised, the model or the system swapped."""
from __future__ import annotations

import hashlib
import io
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

import coils
import verify
from checker import replay
from checker._arith import I, matmul, sin, tanh

sys.path.insert(0, str(Path(__file__).with_name("verify")))
from grid_fixtures import saddle_system, stabilising_model  # noqa: E402


@pytest.fixture(scope="module")
def proven(tmp_path_factory):
    """A passed grid certificate of the saddle stabilised by a hand-set controller, its proof and model."""
    folder = tmp_path_factory.mktemp("proof")
    system = saddle_system()
    coils.save_checkpoint(folder / "model.pt", stabilising_model(system), train_config=None, dataset={}, metrics={})
    certificate = verify.certify_file(folder / "model.pt", system=system, checks=["grid"], workers=1)
    assert certificate.checks["grid"].status == "pass"
    certificate.write(folder / "certificate.json")
    return folder, system


def _copy(proven, tmp_path) -> Path:
    folder, _ = proven
    for name in ("model.pt", "certificate.json", "certificate.grid.proof.npy"):
        shutil.copy(folder / name, tmp_path / name)
    return tmp_path


def _rewrite(folder: Path, cells: np.ndarray | None = None, level_factor: float = 1.0) -> None:
    """Edit the proof and/or the level, and re-hash the proof in the certificate as a forger would."""
    path, proof = folder / "certificate.json", folder / "certificate.grid.proof.npy"
    document = json.loads(path.read_text())
    if cells is not None:
        buffer = io.BytesIO()
        np.save(buffer, cells, allow_pickle=False)
        proof.write_bytes(buffer.getvalue())
    document["checks"]["grid"]["details"]["proof"]["sha256"] = hashlib.sha256(proof.read_bytes()).hexdigest()
    document["checks"]["grid"]["terms"]["level"]["value"] *= level_factor
    path.write_text(json.dumps(document))


def test_an_untouched_proof_is_replayed(proven, tmp_path):
    folder = _copy(proven, tmp_path)
    result = replay(folder / "certificate.json", folder / "model.pt", proven[1])
    assert result.accepted, result.failures
    assert "stays in it and reaches the ball" in result.claim and result.boxes >= result.cells > 0


def test_a_proof_edited_without_its_hash_is_rejected(proven, tmp_path):
    folder = _copy(proven, tmp_path)
    cells = np.load(folder / "certificate.grid.proof.npy")
    cells[0, -1] = -1.0
    np.save(folder / "certificate.grid.proof.npy", cells)
    result = replay(folder / "certificate.json", folder / "model.pt", proven[1])
    assert not result.accepted and "SHA-256" in result.failures[0]


def test_a_removed_cell_is_rejected(proven, tmp_path):
    folder = _copy(proven, tmp_path)
    cells = np.load(folder / "certificate.grid.proof.npy")
    _rewrite(folder, cells=cells[1:])
    result = replay(folder / "certificate.json", folder / "model.pt", proven[1])
    assert not result.accepted and "cover X" in result.failures[0]


def test_a_raised_level_is_rejected(proven, tmp_path):
    folder = _copy(proven, tmp_path)
    _rewrite(folder, level_factor=1.5)
    result = replay(folder / "certificate.json", folder / "model.pt", proven[1])
    assert not result.accepted and "refuted" in result.failures[0]


def test_lowered_bounds_in_the_proof_change_nothing_the_checker_trusts(proven, tmp_path):
    """The claimed bounds are never used: lowered to nonsense, the proof still replays, and with
    the level raised to what they would 'allow' it is refuted."""
    folder = _copy(proven, tmp_path)
    cells = np.load(folder / "certificate.grid.proof.npy")
    n = 2
    cells[:, 2 * n + 1:] = -1e9  # v_lo, v_hi, vdot_hi
    _rewrite(folder, cells=cells)
    assert replay(folder / "certificate.json", folder / "model.pt", proven[1]).accepted
    _rewrite(folder, level_factor=1.5)
    assert not replay(folder / "certificate.json", folder / "model.pt", proven[1]).accepted


def test_a_swapped_model_or_system_is_rejected(proven, tmp_path):
    folder = _copy(proven, tmp_path)
    other = coils.CoILSModel(proven[1], coils.ModelConfig(hidden_f=(8,), hidden_u=(8,), hidden_v=(8,)))
    coils.save_checkpoint(folder / "other.pt", other, train_config=None, dataset={}, metrics={})
    swapped = replay(folder / "certificate.json", folder / "other.pt", proven[1])
    assert not swapped.accepted and "model file" in swapped.failures[0]
    variant = saddle_system(a=0.6)
    result = replay(folder / "certificate.json", folder / "model.pt", variant)
    assert not result.accepted and "system" in result.failures[0]


def test_the_checker_cli_exit_codes(proven, tmp_path, capsys):
    from checker._cli import main

    folder = _copy(proven, tmp_path)
    assert main([str(folder / "certificate.json"), "--quiet"]) == 2  # a user system must be named
    assert "--system" in capsys.readouterr().err


def test_the_checker_says_what_it_did_not_replay(proven, tmp_path, capsys, monkeypatch):
    """An asymptotic claim also rests on the stability check, which coils-check does not replay."""
    from checker import _cli

    folder = _copy(proven, tmp_path)
    monkeypatch.setattr(_cli, "_system", lambda certificate, named: proven[1])
    assert _cli.main([str(folder / "certificate.json"), "--quiet"]) == 0
    assert "not replayed" not in capsys.readouterr().out  # the claim is practical: nothing else to say
    document = json.loads((folder / "certificate.json").read_text())
    document["claim"]["level"] = "asymptotic"
    (folder / "certificate.json").write_text(json.dumps(document))
    assert _cli.main([str(folder / "certificate.json"), "--quiet"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("replayed (") and lines[1].startswith("not replayed: the stability check")


def test_checker_arithmetic_encloses_exact_values():
    """The checker's own primitives against mpmath at 200 bits (no slack beyond rounding)."""
    import mpmath

    mpmath.mp.prec = 200
    rng = np.random.default_rng(0)
    x = rng.uniform(-6, 6, 500)
    for ours, exact in ((tanh, mpmath.tanh), (sin, mpmath.sin)):
        got = ours(I(x))
        for xi, lo, hi in zip(x, got.lo, got.hi):
            value = exact(mpmath.mpf(float(xi)))
            assert mpmath.mpf(float(lo)) <= value <= mpmath.mpf(float(hi))
    weight = rng.normal(size=(7, 50))
    box = I(rng.uniform(-1, 0, (20, 50)), rng.uniform(0, 1, (20, 50)))
    bias = rng.normal(size=7)
    out = matmul(box, weight, bias)
    corners = box.lo[:, None, :] * (weight[None] > 0) + box.hi[:, None, :] * (weight[None] <= 0)
    lowest = [[sum(mpmath.mpf(float(c)) * mpmath.mpf(float(w)) for c, w in zip(row, weight[m])) + mpmath.mpf(float(bias[m]))
               for m, row in enumerate(rows)] for rows in corners]  # each output's exact minimum over the box
    assert all(mpmath.mpf(float(out.lo[b, m])) <= lowest[b][m] for b in range(20) for m in range(7))
