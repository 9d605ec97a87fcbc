"""coils-check replays a grid proof on its own, and catches every tampering: the proof edited,
a cell removed, the level raised, the model or the system swapped. Its tiling test is exact on
partitions of thousands of cells in 3 and 4 dimensions (a cell one ulp off is caught), and it
replays 4-dimensional proofs in an arithmetic that encloses the cart-pole's V and Vdot. It
replays the stability proof too, and rejects P edited, the Krawczyk box moved, the level raised,
the proof swapped, or the certificate's stability terms edited."""
from __future__ import annotations

import hashlib
import io
import json
import shutil
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import torch

import coils
import verify
import verify.checks._grid as grid_check_module
from checker import _tiling, replay
from test_bundled import _gate as gated_checks  # reports/gate.txt: the gated models and their checks
from test_bundled import DATA_ONLY, _system_argument  # the bundled data-only certificates' folders
from checker._arith import I, matmul, sin, tanh
from checker._model import Model
from checker._replay import covers, percent_down

sys.path.insert(0, str(Path(__file__).with_name("verify")))
from grid_fixtures import EPS_PD, fragile_system, saddle_system, shear_system, stabilising_model, zero_model  # noqa: E402


@pytest.fixture(scope="module")
def proven(tmp_path_factory):
    """A passed grid and stability certificate (asymptotic claim) of the saddle stabilised by a
    hand-set controller, its proofs and model (the simulated basin, an estimate, coarse)."""
    folder = tmp_path_factory.mktemp("proof")
    system = saddle_system()
    coils.save_checkpoint(folder / "model.pt", stabilising_model(system), train_config=None, dataset={}, metrics={})
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid_check_module, "BASIN_STEP", 0.1)
        certificate = verify.certify_file(folder / "model.pt", system=system, checks=["grid", "stability"], workers=1)
    assert certificate.claim.level.value == "asymptotic"
    certificate.write(folder / "certificate.json")
    return folder, system


def _copy(proven, tmp_path) -> Path:
    folder, _ = proven
    for name in ("model.pt", "certificate.json", "certificate.grid.proof.npy", "certificate.stability.proof.json"):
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


def test_the_replayed_share_lies_between_the_certificates_and_the_exact_share(proven, tmp_path):
    """The fixture's V is eps_pd ||x||^2 exactly, so the origin's component of {V <= c} is the
    disc of radius sqrt(c / eps_pd) inside X = [-1, 1]^2, of share pi c / (4 eps_pd): the
    checker's lower bound of it is below that, at least the certificate's, and said."""
    folder = _copy(proven, tmp_path)
    result = replay(folder / "certificate.json", folder / "model.pt", proven[1])
    assert result.accepted, result.failures
    document = json.loads((folder / "certificate.json").read_text())
    terms = document["checks"]["grid"]["terms"]
    exact = np.pi * terms["level"]["value"] / (4 * EPS_PD)
    stated = terms["certified_area_fraction_lower"]["value"]
    assert 0.0 < stated <= result.share < exact
    assert f"at least {percent_down(result.share)} of X" in result.claim


@pytest.mark.parametrize("where", ["term", "claim"])
def test_a_raised_share_of_the_certified_set_is_rejected(proven, tmp_path, where):
    """The check's or the claim's lower bound of the share raised past what the cells prove
    (the proof and its hash untouched), as a forger would: not replayed."""
    folder = _copy(proven, tmp_path)
    path = folder / "certificate.json"
    honest = replay(path, folder / "model.pt", proven[1]).share
    document = json.loads(path.read_text())
    raised = float(honest) * 1.001
    if where == "term":
        document["checks"]["grid"]["terms"]["certified_area_fraction_lower"]["value"] = raised
    else:
        document["claim"]["area_fraction_lower"] = raised
    path.write_text(json.dumps(document))
    result = replay(path, folder / "model.pt", proven[1])
    whose = "the check's" if where == "term" else "the claim's"
    assert not result.accepted and f"{whose} lower bound of the certified set's share of X" in result.failures[0]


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


def test_the_checker_replays_an_asymptotic_claim_whole(proven, tmp_path, capsys, monkeypatch):
    """Both proofs replayed, and said so; a practical claim rests on the grid proof alone."""
    from checker import _cli

    folder = _copy(proven, tmp_path)
    monkeypatch.setattr(_cli, "_system", lambda certificate, named: proven[1])
    assert _cli.main([str(folder / "certificate.json"), "--quiet"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("replayed the grid proof (") and lines[1].startswith("replayed the stability proof")
    assert lines[2].startswith("replayed whole: the certificate's asymptotic claim")
    document = json.loads((folder / "certificate.json").read_text())
    del document["checks"]["stability"]  # a practical claim without a stability check: the grid proof alone
    document["claim"].update(level="practical", checks=["grid"])
    document["required"] = ["grid"]
    (folder / "certificate.json").write_text(json.dumps(document))
    assert _cli.main([str(folder / "certificate.json"), "--quiet"]) == 0
    assert capsys.readouterr().out.splitlines()[1:] == []


@pytest.mark.parametrize("level", ["asymptotic ", "reach", "practical"])
def test_a_relabelled_claim_does_not_skip_the_stability_replay(proven, tmp_path, capsys, monkeypatch, level):
    """A forger who labels an asymptotic certificate's claim otherwise (a trailing space, an
    unknown rung, or "practical" while its stability check still passes) and breaks the stability
    proof is refused: the level must be a known rung, and a passed stability check is replayed."""
    from checker import _cli

    folder = _copy(proven, tmp_path)
    _forge(folder, lambda proof: proof["ellipsoid"].update(level=proof["ellipsoid"]["level"] * 10))
    document = json.loads((folder / "certificate.json").read_text())
    document["claim"]["level"] = level
    (folder / "certificate.json").write_text(json.dumps(document))
    monkeypatch.setattr(_cli, "_system", lambda certificate, named: proven[1])
    assert _cli.main([str(folder / "certificate.json"), "--quiet"]) == 1
    last = capsys.readouterr().out.splitlines()[-1]
    assert last.startswith("not replayed: "), last


@pytest.mark.parametrize("ulps", [1, 2, 3, 8])
def test_a_widening_by_several_ulps_is_that_many_steps_of_nextafter(ulps):
    """The one-pass widening (bit patterns as ordered integers) moves every float, zeros,
    subnormals, the largest floats and infinities included, exactly as ``ulps`` calls of
    ``np.nextafter`` do, in both directions and for a 0-d input."""
    from checker._arith import _down, _up
    rng = np.random.default_rng(ulps)
    x = rng.standard_normal(20_000) * np.exp(rng.uniform(-745, 709, 20_000))
    tiny, big = 5e-324, np.finfo(np.float64).max
    x = np.concatenate([x, [0.0, -0.0, tiny, -tiny, 3 * tiny, -3 * tiny, 2.0**-1022, -2.0**-1022, big, -big,
                            np.inf, -np.inf, 1.0, -1.0]])
    for widen, towards in ((_up, np.inf), (_down, -np.inf)):
        expected = x
        with np.errstate(over="ignore"):  # the largest float steps to inf
            for _ in range(ulps):
                expected = np.nextafter(expected, towards)
            widened = widen(x, ulps)
        np.testing.assert_array_equal(widened, expected)
        assert np.shape(widen(np.float64(1.0), ulps)) == () and widen(1.0, ulps) == expected[-2]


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


# --- the tiling test (checker._tiling) ----------------------------------------------------------

OVERLAP, SHORT = "two cells overlap", "the cells do not cover X (their volumes do not add up to X's)"


def _bisected(n: int, cells: int, seed: int, initial: int = 3, every_side: bool = False):
    """A partition of a box X (sides of different widths) into about ``cells`` cells: a regular
    grid of ``initial`` cells per side, refined by bisecting cells along their widest side
    relative to X (or, ``every_side``, along every side at once, as verify does), mostly near
    a sphere (so cells of many sizes meet); rows shuffled."""
    rng = np.random.default_rng(seed)
    x_lb, x_ub = -1.0 - 0.3 * np.arange(n), 0.7 + 0.2 * np.arange(n)
    edges = [np.linspace(a, b, initial + 1) for a, b in zip(x_lb, x_ub)]
    lo = np.stack([g.ravel() for g in np.meshgrid(*[e[:-1] for e in edges], indexing="ij")], 1)
    hi = np.stack([g.ravel() for g in np.meshgrid(*[e[1:] for e in edges], indexing="ij")], 1)
    while len(lo) < cells:
        near = np.exp(-8 * np.abs(np.linalg.norm(0.5 * (lo + hi), axis=1) - 0.6))
        take = rng.choice(len(lo), size=max(1, len(lo) // 8), replace=False, p=near / near.sum())
        for axis in (range(n) if every_side else [np.argmax((hi[take] - lo[take]) / (x_ub - x_lb), axis=1)]):
            rows = np.arange(len(take))
            cut = 0.5 * (lo[take, axis] + hi[take, axis])
            upper_lo, upper_hi = lo[take], hi[take]
            upper_lo[rows, axis] = cut
            hi[take, axis] = cut
            lo, hi = np.vstack([lo, upper_lo]), np.vstack([hi, upper_hi])
            take = np.concatenate([take, np.arange(len(lo) - len(rows), len(lo))])
    order = rng.permutation(len(lo))
    return lo[order], hi[order], x_lb, x_ub


def _reference_covers(lo, hi, x_lb, x_ub) -> str | None:
    """The tiling test by brute force: every pair of cells, and every volume in fractions."""
    if not (np.all(lo >= x_lb) and np.all(hi <= x_ub) and np.all(lo < hi)):
        return "a cell lies outside X or is empty"
    meet = np.all((lo[:, None] < hi[None]) & (lo[None] < hi[:, None]), axis=2)
    if (meet & ~np.eye(len(lo), dtype=bool)).any():
        return OVERLAP

    def measure(a, b):
        return np.prod([Fraction(float(h)) - Fraction(float(l)) for l, h in zip(a, b)])

    return None if sum(map(measure, lo, hi)) == measure(x_lb, x_ub) else SHORT


def _interior_face(lo, hi, x_ub, rng) -> tuple[int, int]:
    """A cell and a dimension in which its upper face lies inside X (a neighbour beyond it)."""
    k, d = np.argwhere(hi < x_ub)[rng.integers(np.sum(hi < x_ub))]
    return int(k), int(d)


@pytest.mark.parametrize("n", [3, 4])
def test_partitions_by_bisection_tile_X(n):
    """A few thousand cells of many sizes, in 3 and 4 dimensions: accepted, and also by the k-d
    tree test alone (the cells unmerged); the merge leaves few boxes to it."""
    lo, hi, x_lb, x_ub = _bisected(n, 3000, seed=n)
    assert len(np.unique(np.prod(hi - lo, axis=1).round(12))) >= 10
    assert covers(lo, hi, x_lb, x_ub) is None
    assert len(_tiling.merged(lo, hi)[0]) < len(lo) / 10
    assert not _tiling.overlap(lo, hi)
    assert _tiling.volume(lo, hi) == _tiling.volume(x_lb[None], x_ub[None])


@pytest.mark.parametrize("n", [2, 3, 4])
def test_cells_split_in_2_to_the_n_merge_back_to_X(n):
    """verify's refinement (every side halved at once) of a grid of 4 cells per side."""
    lo, hi, x_lb, x_ub = _bisected(n, 3000, seed=n, initial=4, every_side=True)
    merged_lo, merged_hi = _tiling.merged(lo, hi)
    assert len(lo) > 1000 and np.array_equal(merged_lo, [x_lb]) and np.array_equal(merged_hi, [x_ub])


@pytest.mark.parametrize("n", [3, 4])
@pytest.mark.parametrize("side", ["hi", "lo"])
def test_a_cell_nudged_one_ulp_into_its_neighbour_overlaps(n, side):
    lo, hi, x_lb, x_ub = _bisected(n, 3000, seed=10 + n)
    rng = np.random.default_rng(n)
    for _ in range(5):
        nudged_lo, nudged_hi = lo.copy(), hi.copy()
        if side == "hi":
            k, d = _interior_face(lo, hi, x_ub, rng)
            nudged_hi[k, d] = np.nextafter(hi[k, d], np.inf)
        else:
            k, d = _interior_face(-hi, -lo, -x_lb, rng)
            nudged_lo[k, d] = np.nextafter(lo[k, d], -np.inf)
        assert covers(nudged_lo, nudged_hi, x_lb, x_ub) == OVERLAP
        assert _tiling.overlap(nudged_lo, nudged_hi)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_the_candidate_search_misses_no_one_ulp_overlap(n):
    """A regular grid of equal cells, and the same with its middle cell halved (the k-d tree's
    radius is tight there): the middle cell or a half grown one ulp into a neighbour, on either
    side in each dimension, is found."""
    edges = np.linspace(-1.3, 1.1, 6)
    lo = np.stack([g.ravel() for g in np.meshgrid(*[edges[:-1]] * n, indexing="ij")], 1)
    hi = np.stack([g.ravel() for g in np.meshgrid(*[edges[1:]] * n, indexing="ij")], 1)
    middle = len(lo) // 2
    halved_lo, halved_hi = np.vstack([lo, lo[middle]]), np.vstack([hi, hi[middle]])
    halved_hi[middle, 0] = halved_lo[-1, 0] = 0.5 * (lo[middle, 0] + hi[middle, 0])
    for grid_lo, grid_hi, cells in ((lo, hi, [middle]), (halved_lo, halved_hi, [middle, -1])):
        assert not _tiling.overlap(grid_lo, grid_hi)
        for cell in cells:
            for d in range(n):
                grown_lo, grown_hi = grid_lo.copy(), grid_hi.copy()
                grown_lo[cell, d] = np.nextafter(grid_lo[cell, d], -np.inf)
                grown_hi[cell, d] = np.nextafter(grid_hi[cell, d], np.inf)
                assert _tiling.overlap(grown_lo, grid_hi) and _tiling.overlap(grid_lo, grown_hi), (cell, d)


@pytest.mark.parametrize("n", [3, 4])
def test_a_removed_duplicated_or_one_ulp_short_cell_is_caught(n):
    lo, hi, x_lb, x_ub = _bisected(n, 3000, seed=20 + n)
    rng = np.random.default_rng(n)
    for k in rng.choice(len(lo), 3, replace=False):
        assert covers(np.delete(lo, k, 0), np.delete(hi, k, 0), x_lb, x_ub) == SHORT
        assert covers(np.insert(lo, 0, lo[k], 0), np.insert(hi, 0, hi[k], 0), x_lb, x_ub) == OVERLAP
        cell, d = _interior_face(lo, hi, x_ub, rng)
        short = hi.copy()
        short[cell, d] = np.nextafter(hi[cell, d], -np.inf)
        assert covers(lo, short, x_lb, x_ub) == SHORT


def test_the_proof_of_the_fixture_tiles_X(proven):
    """The 2-D proof of cells of different sizes that verify wrote."""
    folder, system = proven
    cells = np.load(folder / "certificate.grid.proof.npy")
    lo, hi = cells[:, :2], cells[:, 2:4]
    assert len(np.unique(hi - lo, axis=0)) > 1
    assert covers(lo, hi, np.array(system.x_lb), np.array(system.x_ub)) is None


def test_a_tiling_no_merge_reduces_is_tested_exactly():
    """The pinwheel (five boxes, no two of which form a box) tiles its square: accepted by the
    exact tests that follow the merge; pushed one ulp into its centre, one box overlaps."""
    lo = np.array([[0, 0], [2, 0], [1, 2], [0, 1], [1, 1]], dtype=float) * 0.1
    hi = np.array([[2, 1], [3, 2], [3, 3], [1, 3], [2, 2]], dtype=float) * 0.1
    x_lb, x_ub = np.zeros(2), np.full(2, 0.30000000000000004)  # 3 * 0.1, as the corners are rounded
    assert len(_tiling.merged(lo, hi)[0]) == 5
    assert covers(lo, hi, x_lb, x_ub) is None
    hi[0, 1] = np.nextafter(hi[0, 1], np.inf)
    assert covers(lo, hi, x_lb, x_ub) == OVERLAP


def test_the_tiling_test_agrees_with_brute_force():
    """Small partitions, some edited as a forger would (a bound moved by an ulp or more, a cell
    dropped, duplicated or split off-centre): the same verdict as every pair and every volume
    in fractions."""
    rng = np.random.default_rng(0)
    verdicts = set()
    for trial in range(90):
        n = 2 + trial % 3
        lo, hi, x_lb, x_ub = _bisected(n, int(rng.integers(20, 100)), seed=trial, initial=int(rng.integers(1, 4)))
        edit = trial % 6
        k, d = int(rng.integers(len(lo))), int(rng.integers(n))
        if edit == 1:
            bound = lo if rng.random() < 0.5 else hi
            bound[k, d] = np.nextafter(bound[k, d], np.inf if rng.random() < 0.5 else -np.inf)
        elif edit == 2:
            hi[k, d] += rng.uniform(-0.5, 0.5) * (hi[k, d] - lo[k, d])
        elif edit == 3:
            lo, hi = np.delete(lo, k, 0), np.delete(hi, k, 0)
        elif edit == 4:
            lo, hi = np.vstack([lo, lo[k]]), np.vstack([hi, hi[k]])
        elif edit == 5:  # a valid tiling the merge cannot retrace: one cell cut at a third
            cut = lo[k, d] + (hi[k, d] - lo[k, d]) / 3
            upper_lo = lo[k].copy()
            upper_lo[d] = cut
            lo, hi = np.vstack([lo, upper_lo]), np.vstack([hi, hi[k]])
            hi[k, d] = cut
        verdict = _reference_covers(lo, hi, x_lb, x_ub)
        assert covers(lo, hi, x_lb, x_ub) == verdict, (trial, edit)
        verdicts.add(verdict)
    assert {None, OVERLAP, SHORT} <= verdicts


def test_touching_pairs_agree_with_brute_force():
    """Partitions with cells of many sizes, some cells moved apart by an ulp or shrunk off their
    neighbours: exactly the pairs of closed boxes that share a point."""
    rng = np.random.default_rng(2)
    for trial in range(30):
        n = 2 + trial % 3
        lo, hi, _, _ = _bisected(n, int(rng.integers(20, 120)), seed=100 + trial, initial=int(rng.integers(1, 4)))
        for k in rng.choice(len(lo), size=3, replace=False):
            d = int(rng.integers(n))
            if trial % 2:
                lo[k, d] = np.nextafter(lo[k, d], np.inf)
            else:
                hi[k, d] -= 0.25 * (hi[k, d] - lo[k, d])
        touch = np.all((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None]), axis=2) & ~np.eye(len(lo), dtype=bool)
        found = np.zeros_like(touch)
        pairs = _tiling.touching_pairs(lo, hi)
        found[pairs[:, 0], pairs[:, 1]] = found[pairs[:, 1], pairs[:, 0]] = True
        assert np.array_equal(found, touch), trial
    assert _tiling.touching_pairs(lo[:1], hi[:1]).shape == (0, 2)


def test_the_volume_is_exact_for_any_floats():
    """Boxes with bounds of every magnitude, subnormal to huge, and widths that do not round
    exactly: the integer sum equals the sum in fractions."""
    rng = np.random.default_rng(1)
    n = 3
    lo = rng.normal(size=(400, n)) * 10.0 ** rng.integers(-320, 300, (400, n))
    hi = lo + np.abs(rng.normal(size=(400, n))) * 10.0 ** rng.integers(-320, 10, (400, n)) + 5e-324
    lo[:100], hi[:100] = np.round(lo[:100], 3), np.round(lo[:100], 3) + 0.125  # repeated widths
    exact = sum(np.prod([Fraction(float(h)) - Fraction(float(l)) for l, h in zip(a, b)]) for a, b in zip(lo, hi))
    assert _tiling.volume(lo, hi) == exact * 2 ** (1074 * n)


# --- four dimensions: the checker's arithmetic on sin, cos, products and quotients --------------

def _cart_pole() -> coils.System:
    """The cart-pole (Barto, Sutton and Anderson 1983), x = [position, velocity, angle, rate]."""
    def rhs(x, u, m, p):
        total, arm = p["cart"] + p["pole"], p["pole"] * p["l"]
        sin, cos = m.sin(x[2]), m.cos(x[2])
        push = (u[0] + arm * x[3] * x[3] * sin) / total
        turn = (p["g"] * sin - cos * push) / (p["l"] * (4.0 / 3.0 - p["pole"] * cos * cos / total))
        return [x[1], push - arm * turn * cos / total, x[3], turn]

    return coils.System(name="cart_pole", formula="cart-pole (Barto et al. 1983)", x_lb=(-1.0, -1.0, -0.5, -1.0),
                        x_ub=(1.0, 1.0, 0.5, 1.0), u_lim=(10.0,), rhs=rhs,
                        params={"cart": 1.0, "pole": 0.1, "l": 0.5, "g": 9.8})


def _wobbly() -> coils.System:
    """A stable 4-state system with sin, cos, products and quotients: with u* small and
    V = eps_pd ||x||^2, Vdot < 0 away from the origin."""
    def rhs(x, u, m, p):
        return [-x[0] + p["a"] * x[1] * m.cos(x[2]),
                -x[1] + p["b"] * m.sin(x[3]) / (2.0 + m.cos(x[0])) + 0.1 * u[0],
                -x[2] + p["b"] * x[0] * x[3] / (3.0 - m.sin(x[1])),
                -x[3] - p["a"] * x[0] + 0.1 * u[0] * m.cos(x[3])]

    return coils.System(name="wobbly", formula="x0' = -x0 + a x1 cos x2; x1' = -x1 + b sin x3 / (2 + cos x0) + u/10; "
                        "x2' = -x2 + b x0 x3 / (3 - sin x1); x3' = -x3 - a x0 + u cos(x3) / 10",
                        x_lb=(-1.0,) * 4, x_ub=(1.0,) * 4, u_lim=(1.0,), rhs=rhs, params={"a": 0.3, "b": 0.2})


def test_the_checker_encloses_v_and_vdot_of_a_four_state_system(tmp_path):
    """V and the true Vdot of a random model on the cart-pole, over random boxes: the checker's
    enclosures contain the values at points inside (evaluated by coils in float64)."""
    system = _cart_pole()
    torch.manual_seed(0)
    model = coils.CoILSModel(system, coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8))).double()
    coils.save_checkpoint(tmp_path / "model.pt", model, train_config=None, dataset={}, metrics={})
    ours = Model.from_payload(torch.load(tmp_path / "model.pt", map_location="cpu", weights_only=True))
    rng = np.random.default_rng(0)
    x_lb, x_ub = np.array(system.x_lb), np.array(system.x_ub)
    lo = rng.uniform(x_lb, x_ub, (100, 4))
    hi = np.minimum(lo + rng.uniform(0, 0.2, (100, 4)) * (x_ub - x_lb), x_ub)
    value, vdot = ours.true_decrease(system, lo, hi)
    points = torch.tensor(lo[:, None] + rng.uniform(0, 1, (100, 8, 4)) * (hi - lo)[:, None]).reshape(-1, 4)
    v, grad = model.lyapunov(points)
    rate = (grad * system.f(points, model.u_star(points))).sum(-1)
    for enclosure, exact in ((value, v), (vdot, rate)):
        exact = exact.detach().numpy().reshape(100, 8)
        slack = 1e-12 * (1 + np.abs(exact))  # the points' own float64 rounding
        assert np.all(enclosure.lo[:, None] <= exact + slack) and np.all(exact - slack <= enclosure.hi[:, None])
        assert np.all(enclosure.hi - enclosure.lo < 1e3 * (1 + np.ptp(exact, axis=1)))  # and not vacuous


def _hand_made_certificate(folder: Path, system: coils.System, lo: np.ndarray, hi: np.ndarray,
                           level: float, radius: float) -> Path:
    """A certificate claiming the grid check on the cells [lo, hi] at ``level`` (a zero V-net:
    V = eps_pd ||x||^2, and a small random controller), written by hand: the checker trusts
    none of it but the claim."""
    model = coils.CoILSModel(system, coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8))).double()
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
        for layer in model.g_u.linears:
            layer.weight.copy_(0.1 * torch.randn(layer.weight.shape, generator=generator, dtype=torch.float64))
    coils.save_checkpoint(folder / "model.pt", model, train_config=None, dataset={}, metrics={})
    buffer = io.BytesIO()
    np.save(buffer, np.hstack([lo, hi, np.zeros((len(lo), 4))]), allow_pickle=False)
    (folder / "certificate.grid.proof.npy").write_bytes(buffer.getvalue())

    def sha256(name: str) -> str:
        return hashlib.sha256((folder / name).read_bytes()).hexdigest()

    grid = {"status": "pass", "details": {"proof": {"sha256": sha256("certificate.grid.proof.npy")}},
            "terms": {"level": {"value": level}, "excluded_radius": {"value": radius},
                      "certified_area_fraction_lower": {"value": 0.0}}}
    document = {"model": {"sha256": sha256("model.pt")}, "checks": {"grid": grid},
                "system": {"formula": system.formula, "parameters": dict(system.params), "x_lb": list(system.x_lb),
                           "x_ub": list(system.x_ub), "u_lim": list(system.u_lim), "sound_bounds_of_f": True,
                           "stated_lipschitz_bound": None, "stated_local_lipschitz": False}}
    (folder / "certificate.json").write_text(json.dumps(document))
    return folder / "certificate.json"


def test_a_four_dimensional_proof_is_replayed(tmp_path):
    """256 cells of [-1, 1]^4, split in 16 where the checker cannot decide: the claim at a level
    below min V on the boundary of X (0.5) is replayed; above it, it is refuted."""
    system = _wobbly()
    edges = np.linspace(-1.0, 1.0, 5)
    lo = np.stack([g.ravel() for g in np.meshgrid(*[edges[:-1]] * 4, indexing="ij")], 1)
    hi = np.stack([g.ravel() for g in np.meshgrid(*[edges[1:]] * 4, indexing="ij")], 1)
    result = replay(_hand_made_certificate(tmp_path, system, lo, hi, 0.3, 0.3), tmp_path / "model.pt", system)
    assert result.accepted, result.failures
    assert result.cells == 256 and result.boxes > 256 and (result.boxes - 256) % 16 == 0
    refuted = replay(_hand_made_certificate(tmp_path, system, lo, hi, 0.6, 0.3), tmp_path / "model.pt", system)
    assert not refuted.accepted and "V <= c on the boundary of X" in refuted.failures[0]


# --- the stability replay (checker._stability) ----------------------------------------------------

def _forge(folder: Path, edit_proof=None, edit_check=None) -> None:
    """Edit the stability proof and/or the certificate's stability check, the proof re-hashed and
    the certificate's copies of P and the box updated, as a forger would."""
    path, proof_path = folder / "certificate.json", folder / "certificate.stability.proof.json"
    document, proof = json.loads(path.read_text()), json.loads(proof_path.read_text())
    check = document["checks"]["stability"]
    if edit_proof is not None:
        edit_proof(proof)
        proof_path.write_text(json.dumps(proof))
        check["details"]["lyapunov_matrix"] = proof["lyapunov"]["matrix"]
        check["details"]["equilibrium_box"] = {key: proof["krawczyk"][key] for key in ("lo", "hi")}
        check["terms"]["ellipsoid_level"]["value"] = proof["ellipsoid"]["level"]
    if edit_check is not None:
        edit_check(check)
    check["details"]["proof"]["sha256"] = hashlib.sha256(proof_path.read_bytes()).hexdigest()
    path.write_text(json.dumps(document))


def _check_cli(proven, folder: Path, capsys, monkeypatch) -> tuple[int, str]:
    from checker import _cli

    monkeypatch.setattr(_cli, "_system", lambda certificate, named: proven[1])
    code = _cli.main([str(folder / "certificate.json"), "--quiet"])
    return code, capsys.readouterr().out.splitlines()[-1]


@pytest.mark.parametrize("checks", [["stability", "grid"], [], None, ["stability"]])
def test_a_raised_claim_share_is_rejected_whatever_checks_the_claim_names(proven, tmp_path, capsys, monkeypatch,
                                                                           checks):
    """The claim's share is that of the region proof replayed for it, however the claim orders
    or omits its checks (an asymptotic claim naming only the stability check is replayed from E;
    here the level is practical, so the grid proof is): a raised one is refused."""
    folder = _copy(proven, tmp_path)
    path = folder / "certificate.json"
    document = json.loads(path.read_text())
    document["claim"].update(checks=checks, level="practical", area_fraction_lower=0.99)
    path.write_text(json.dumps(document))
    code, last = _check_cli(proven, folder, capsys, monkeypatch)
    assert code == 1 and "the claim's lower bound of the certified set's share of X, 0.99, is not proven" in last


@pytest.mark.parametrize("path, value, reason", [
    (("checks", "grid", "terms", "certified_area_fraction_lower"), 0.5, "the check's lower bound"),
    (("checks", "grid", "terms", "certified_area_fraction_lower", "value"), "0.5", "the check's lower bound"),
    (("claim", "area_fraction_lower"), float("nan"), "the claim's lower bound"),
    (("claim", "checks"), {"grid": 1}, "list of check names"),
    (("claim", "checks"), 5, "list of check names"),
    (("required",), 5, "required checks are not a list"),
    (("checks",), ["grid"], "checks are not an object"),
    (("claim", "area_fraction_lower"), 2**64, "the claim's lower bound of the certified set's share of X, 1.8"),
    (("claim", "area_fraction_lower"), 10**400, "the claim's lower bound of the certified set's share of X, about 10^400"),
    (("system",), "vanderpol", "not of the shape coils-verify writes"),
    (("checks", "grid", "details"), [], "not of the shape coils-verify writes"),
    (("checks", "stability", "terms"), [], "not of the shape coils-verify writes"),
])
def test_a_malformed_certificate_is_one_line_not_replayed(proven, tmp_path, capsys, monkeypatch, path, value, reason):
    folder = _copy(proven, tmp_path)
    document = json.loads((folder / "certificate.json").read_text())
    entry = document
    for key in path[:-1]:
        entry = entry[key]
    entry[path[-1]] = value
    (folder / "certificate.json").write_text(json.dumps(document))
    code, last = _check_cli(proven, folder, capsys, monkeypatch)
    assert code == 1 and last.startswith("not replayed: ") and reason in last


def test_a_certificate_with_a_number_too_long_to_read_is_an_input_error(proven, tmp_path, capsys):
    from checker._cli import main

    folder = _copy(proven, tmp_path)
    path = folder / "certificate.json"
    path.write_text(path.read_text().replace('"area_fraction_lower": ', '"area_fraction_lower": 1' + "0" * 5000 + ", \"x\": ", 1))
    assert main([str(path), "--quiet", "--system", "vanderpol"]) == 2
    assert "is not a certificate JSON file" in capsys.readouterr().err


def _raised_level(proof: dict) -> None:
    """rho raised 20-fold, and the cover (8 x 8 boxes) redrawn around the larger E as verify would."""
    proof["ellipsoid"]["level"] *= 20.0
    lo, hi = (np.array(proof["krawczyk"][key]) for key in ("lo", "hi"))
    half = 1.01 * np.sqrt(proof["ellipsoid"]["level"] / np.array(proof["lyapunov"]["shifts"]))
    edges = [np.linspace(a, b, 9) for a, b in zip(lo - half, hi + half)]
    index = np.array(np.meshgrid(np.arange(8), np.arange(8), indexing="ij")).reshape(2, -1).T
    proof["ellipsoid"]["cover"] = {"lo": [[edges[d][i[d]] for d in range(2)] for i in index],
                                   "hi": [[edges[d][i[d] + 1] for d in range(2)] for i in index]}


def _moved_box(proof: dict) -> None:
    width = np.array(proof["krawczyk"]["hi"]) - np.array(proof["krawczyk"]["lo"])
    for key in ("lo", "hi", "midpoint"):
        proof["krawczyk"][key] = (np.array(proof["krawczyk"][key]) + 0.01 + 10 * width).tolist()


def _edited_p(proof: dict) -> None:
    p = np.array(proof["lyapunov"]["matrix"])
    p[0, 1] = p[1, 0] = 1.2 * np.sqrt(p[0, 0] * p[1, 1])  # indefinite
    proof["lyapunov"]["matrix"] = p.tolist()


def _scaled_term(name: str, factor: float):
    def edit(check: dict) -> None:
        check["terms"][name]["value"] *= factor
    return edit


@pytest.mark.parametrize("edit_proof, edit_check, reason", [
    (_edited_p, None, "not proven positive definite: P"),
    (_moved_box, None, "Krawczyk operator"),
    (_raised_level, None, "decrease of W"),
    (lambda proof: proof["ellipsoid"].update(level=proof["ellipsoid"]["level"] * 4), None, "do not cover E"),
    (lambda proof: proof["ellipsoid"].update(decay_rate=proof["ellipsoid"]["decay_rate"] * 50), None, "decrease of W"),
    (lambda proof: proof["balls"].update(driven_radius=0.5, excluded_radius=0.5), None, "driven ball ||x|| <= 0.5 is not proven"),
    (None, _scaled_term("equilibrium_norm", 1e-3), "||x_e|| may exceed"),
    (None, _scaled_term("ellipsoid_level", 1.5), "level is not the proof's"),
    (None, _scaled_term("ellipsoid_ball_radius", 20.0), "not proven inside E"),
    (None, _scaled_term("excluded_radius", 0.5), "not the grid check's"),
    (None, _scaled_term("decay_rate", 2.0), "decay rate exceeds"),
    (None, _scaled_term("equilibrium_box_width", 2.0), "side is not the claimed one"),
])
def test_a_tampered_stability_proof_or_claim_is_rejected(proven, tmp_path, capsys, monkeypatch, edit_proof,
                                                         edit_check, reason):
    folder = _copy(proven, tmp_path)
    _forge(folder, edit_proof, edit_check)
    code, last = _check_cli(proven, folder, capsys, monkeypatch)
    assert code == 1 and last.startswith("not replayed: the stability proof: ") and reason in last, last


def test_a_cover_of_e_larger_than_the_checker_replays_is_refused(proven, tmp_path, capsys, monkeypatch):
    """The checker's cost grows with the proof's cover of E: a cover of more boxes than
    checker._stability.MAX_COVER_BOXES (here lowered to fewer than the proof's) is refused, not
    replayed."""
    from checker import _stability

    folder = _copy(proven, tmp_path)
    boxes = len(json.loads((folder / "certificate.stability.proof.json").read_text())["ellipsoid"]["cover"]["lo"])
    monkeypatch.setattr(_stability, "MAX_COVER_BOXES", boxes - 1)
    code, last = _check_cli(proven, folder, capsys, monkeypatch)
    assert code == 1 and f"cover of E has {boxes} boxes, more than the {boxes - 1} replayed" in last, last
    monkeypatch.setattr(_stability, "MAX_COVER_BOXES", boxes)
    code, last = _check_cli(proven, folder, capsys, monkeypatch)
    assert code == 0, last


def test_a_swapped_or_missing_stability_proof_is_rejected(proven, tmp_path, capsys, monkeypatch):
    folder = _copy(proven, tmp_path)
    proof_path = folder / "certificate.stability.proof.json"
    proof_path.write_text(proof_path.read_text().replace("}", " }", 1))  # the same data, other bytes
    code, last = _check_cli(proven, folder, capsys, monkeypatch)
    assert code == 1 and "SHA-256 differs" in last
    proof_path.unlink()
    code, last = _check_cli(proven, folder, capsys, monkeypatch)
    assert code == 1 and "certificate.stability.proof.json is missing" in last
    document = json.loads((folder / "certificate.json").read_text())
    del document["checks"]["stability"]  # an asymptotic claim without its stability check
    (folder / "certificate.json").write_text(json.dumps(document))
    code, last = _check_cli(proven, folder, capsys, monkeypatch)
    assert code == 1 and "no passed stability check" in last


@pytest.fixture(scope="module")
def attracting(tmp_path_factory):
    """A certificate whose asymptotic claim rests on the stability check's E alone: the shear
    system, whose V = eps ||x||^2 fails the grid check."""
    folder = tmp_path_factory.mktemp("attracting")
    system = shear_system()
    coils.save_checkpoint(folder / "model.pt", zero_model(system), train_config=None, dataset={}, metrics={})
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid_check_module, "BASIN_STEP", 0.1)
        certificate = verify.certify_file(folder / "model.pt", system=system, checks=["grid", "stability"], workers=1,
                                          settings=verify.VerifySettings(grid_max_cells=2000))
    assert certificate.claim.checks == ("stability",)
    certificate.write(folder / "certificate.json")
    return folder, system


def _raised_share(factor: float, where: str):
    def edit(document: dict) -> None:
        if where in ("claim", "both"):
            document["claim"]["area_fraction_lower"] *= factor
        if where in ("term", "both"):
            document["checks"]["stability"]["terms"]["ellipsoid_area_fraction_lower"]["value"] *= factor
    return edit


def _far_equilibrium(document: dict) -> None:
    """The excluded ball shrunk below ||x_e|| in the stability check and its proof (re-hashed), and
    the grid check, whose ball would differ, dropped."""
    del document["checks"]["grid"]
    document["checks"]["stability"]["terms"]["excluded_radius"]["value"] = 1e-7
    folder = Path(document.pop("_folder"))
    proof_path = folder / "certificate.stability.proof.json"
    proof = json.loads(proof_path.read_text())
    proof["balls"].update(excluded_radius=1e-7, driven_radius=1e-7)
    proof_path.write_text(json.dumps(proof))
    document["checks"]["stability"]["terms"]["driven_radius"]["value"] = 1e-7
    document["checks"]["stability"]["details"]["proof"]["sha256"] = hashlib.sha256(proof_path.read_bytes()).hexdigest()


def _huge_ball(document: dict) -> None:
    """The excluded ball blown up past X in the check and its proof (re-hashed, no longer linked
    to E), the grid check dropped."""
    del document["checks"]["grid"]
    stability = document["checks"]["stability"]
    stability["terms"]["excluded_radius"]["value"] = 1e9
    stability["terms"].pop("driven_radius")
    proof_path = Path(document.pop("_folder")) / "certificate.stability.proof.json"
    proof = json.loads(proof_path.read_text())
    proof["balls"].update(excluded_radius=1e9, driven_radius=None)
    proof_path.write_text(json.dumps(proof))
    stability["details"]["proof"]["sha256"] = hashlib.sha256(proof_path.read_bytes()).hexdigest()


def _words(document: dict) -> None:
    document["claim"]["statement"] = "every true trajectory starting in X converges to the origin"
    document["claim"]["area_fraction"] = 1.0


@pytest.mark.parametrize("edit, reason", [
    (None, None),
    (_words, "the claim's statement is not the stability check's sentence of the proven E"),
    (lambda document: document["claim"].update(area_fraction=1.0), "the claim's share of X is not the stability check's"),
    (_huge_ball, "the excluded ball is not strictly inside X"),
    (_raised_share(1.05, "claim"), "the claim's lower bound of E's share of X is not proven"),
    (_raised_share(1.05, "term"), "E's share of X may be below the claimed lower bound"),
    (_raised_share(1.05, "both"), "E's share of X may be below the claimed lower bound"),
    (_far_equilibrium, "x_e is not proven inside the excluded ball"),
    (lambda document: document["claim"].update(area_fraction_lower="0.01"), "the claim's lower bound of E's share"),
    (lambda document: document["checks"]["stability"]["terms"]["ellipsoid_area_fraction_lower"].update(value=None),
     "E's share of X may be below the claimed lower bound"),
])
def test_a_claim_on_e_alone_is_replayed_from_the_stability_proof_and_its_share_checked(
        attracting, tmp_path, capsys, monkeypatch, edit, reason):
    """The stability proof alone is replayed, with E's share of X counted again (vertices of each
    cell, exact volumes): a raised share in the claim or the term is refused, and so are other
    words than the check's sentence of E, another estimate of the share, an excluded ball not
    inside X, and an x_e outside the excluded ball (E then attracts to another point than the
    origin's)."""
    from checker import _cli

    folder = tmp_path
    for name in ("model.pt", "certificate.json", "certificate.stability.proof.json", "certificate.grid.proof.npy"):
        shutil.copy(attracting[0] / name, folder / name)
    if edit is not None:
        document = json.loads((folder / "certificate.json").read_text())
        document["_folder"] = str(folder)
        edit(document)
        document.pop("_folder", None)
        (folder / "certificate.json").write_text(json.dumps(document))
    monkeypatch.setattr(_cli, "_system", lambda certificate, named: attracting[1])
    code = _cli.main([str(folder / "certificate.json"), "--quiet"])
    lines = capsys.readouterr().out.splitlines()
    if reason is None:
        assert code == 0 and lines[0].startswith("replayed the stability proof (") and "of X)" in lines[0]
        assert lines[1] == "replayed whole: the certificate's asymptotic claim (E, from the stability proof alone)"
    else:
        assert code == 1 and lines[-1].startswith("not replayed: the stability proof: ") and reason in lines[-1], lines


def test_a_grid_claim_relabelled_as_resting_on_e_is_refused(proven, tmp_path, capsys, monkeypatch):
    """An asymptotic claim on the grid's set relabelled as resting on the stability check alone
    (to skip the grid replay) keeps the grid's words: refused."""
    folder = _copy(proven, tmp_path)
    document = json.loads((folder / "certificate.json").read_text())
    document["claim"].update(checks=["stability"], area_fraction_lower=0.0)
    (folder / "certificate.json").write_text(json.dumps(document))
    code, last = _check_cli(proven, folder, capsys, monkeypatch)
    assert code == 1 and "the claim's statement is not the stability check's sentence of the proven E" in last


def test_an_e_reaching_beyond_x_is_never_a_claim_on_e():
    """E proven for the formula but reaching outside X (verify never writes one): refused."""
    from checker._stability import Rejected, _claim_on_e

    statement = ("every true trajectory starting in the ellipsoid E = {(x - x_e)^T P (x - x_e) <= 0.5} (about 10.0% "
                 "of X) stays in it and converges exponentially to the true closed loop's equilibrium x_e (||x_e|| <= "
                 "0.001), which is unique in E and locally exponentially stable: E lies in its region of attraction")
    claim = {"statement": statement, "area_fraction": 0.1, "area_fraction_lower": 0.05}
    check = {"details": {"attraction_claim": statement}, "terms": {"ellipsoid_area_fraction": {"value": 0.1}}}
    proven = {"rho": 0.5, "norm": 0.001, "excluded": 0.05, "share": Fraction(1, 10), "ball_inside_x": True,
              "inside_x": True}
    _claim_on_e(claim, check, proven)  # as verify writes it
    with pytest.raises(Rejected, match="E is not proven inside X"):
        _claim_on_e(claim, check, {**proven, "inside_x": False})
    with pytest.raises(Rejected, match="sentence of the proven E"):
        _claim_on_e(claim, check, {**proven, "norm": 0.0011})


def test_an_ellipsoid_not_linked_to_the_ball_is_replayed_alone_and_never_as_the_link(tmp_path, capsys, monkeypatch):
    """The fragile system's E lies inside the excluded ball and the shell is refuted: its proof
    records no driven ball. coils-check replays the claim on E alone; asked for the link (as an
    asymptotic claim on the grid's set would be), it refuses."""
    from checker import _cli
    from checker._stability import replay_stability

    system = fragile_system(0.03)
    coils.save_checkpoint(tmp_path / "model.pt", zero_model(system), train_config=None, dataset={}, metrics={})
    certificate = verify.certify_file(tmp_path / "model.pt", system=system, checks=["stability"], workers=1)
    assert certificate.claim.checks == ("stability",) and "driven_radius" not in certificate.checks["stability"].terms
    certificate.write(tmp_path / "certificate.json")
    monkeypatch.setattr(_cli, "_system", lambda certificate, named: system)
    assert _cli.main([str(tmp_path / "certificate.json"), "--quiet"]) == 0
    assert "is not linked to the excluded ball" in capsys.readouterr().out
    document = json.loads((tmp_path / "certificate.json").read_text())
    ball = document["checks"]["stability"]["terms"]["excluded_radius"]
    document["checks"]["grid"] = {"status": "pass", "terms": {"excluded_radius": ball}}  # as if it had passed
    (tmp_path / "certificate.json").write_text(json.dumps(document))
    linked = replay_stability(tmp_path / "certificate.json", tmp_path / "model.pt", system, needs="link")
    assert not linked.accepted and "does not link E to the grid check's excluded ball" in linked.failures[0]


def test_a_shell_left_to_the_checker_is_replayed_or_refuted(proven, tmp_path):
    """With the driven ball shrunk (the shell between it and B left to the checker's own cover),
    the true Vdot < 0 is replayed on the shell; the saddle's hand-set V decreases there."""
    from checker._stability import replay_stability

    folder = _copy(proven, tmp_path)
    radius = 0.6 * json.loads((folder / "certificate.stability.proof.json").read_text())["balls"]["driven_radius"]
    _forge(folder, lambda proof: proof["balls"].update(driven_radius=radius),
           lambda check: check["terms"]["driven_radius"].update(value=radius))
    result = replay_stability(folder / "certificate.json", folder / "model.pt", proven[1])
    assert result.accepted, result.failures
    assert "Vdot < 0 on the shell" in result.claim and result.boxes > 0


def test_positive_definiteness_is_proven_only_where_it_holds():
    from checker._arith import positive_definite

    matrices = I(np.array([[[2.0, 1.0], [1.0, 2.0]], [[1.0, 2.0], [2.0, 1.0]], [[1.0, 0.0], [0.0, 1e-300]]]))
    assert positive_definite(matrices).tolist() == [True, False, False]  # the last: too close to tell
    wide = I(np.array([[1.0, -0.9], [-0.9, 1.0]]), np.array([[1.0, 0.9], [0.9, 1.0]]))
    assert not positive_definite(wide[None])[0]  # holds [[1, 0.9], [0.9, 1]] but also near-singular members
    assert positive_definite(I(np.eye(3) * 0.5, np.eye(3) + 0.1)[None])[0]


def test_the_checker_jets_enclose_the_closed_loop_jacobian(proven):
    """The checker's Jacobian of f(x, u*(x)) against torch's autograd at random points and boxes."""
    system = proven[1]
    model = Model.from_payload(torch.load(proven[0] / "model.pt", weights_only=True))
    torch_model = stabilising_model(system).double()
    x = np.random.default_rng(1).uniform(-1, 1, (6, 2))
    value, jacobian = model.closed_loop(system, x - 0.01, x + 0.01)
    for k, point in enumerate(torch.tensor(x)):
        exact = torch.autograd.functional.jacobian(lambda z: system.f(z[None], torch_model._u_star(z[None]))[0], point)
        assert np.all((jacobian.lo[k] <= exact.numpy()) & (exact.numpy() <= jacobian.hi[k]))


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(gated_checks()))
def test_every_gated_bundled_certificate_is_replayed_whole(name):
    """CI's gate on the checker: each gated bundled certificate (just recomputed byte for byte by
    tests/test_bundled.py) is replayed by coils-check, as a user runs it, with exit 0 and its
    asymptotic claim replayed whole (the grid and the stability proof)."""
    done = subprocess.run([sys.executable, "-m", "checker._cli", f"reports/{name}/certificate.json", "--quiet"],
                          cwd=Path(__file__).parents[1], capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.splitlines()[-1].startswith("replayed whole"), done.stdout



@pytest.mark.slow
@pytest.mark.parametrize("folder", DATA_ONLY)
def test_every_bundled_data_only_certificate_is_replayed(folder):
    """Each bundled data-only certificate (reports/NAME/data_only/, recomputed byte for byte by
    tests/test_bundled.py) is replayed by coils-check from its proof file, the model's data and
    the stated bounds, as a user without f's formula runs it: exit 0, and the practical claim
    said under its assumptions."""
    done = subprocess.run([sys.executable, "-m", "checker._cli", f"reports/{folder}/certificate.json", "--system",
                           _system_argument(folder), "--quiet"], cwd=Path(__file__).parents[1], capture_output=True,
                          text=True, timeout=1800)
    assert done.returncode == 0, done.stdout + done.stderr
    last = done.stdout.splitlines()[-1]
    assert last.startswith("replayed the local-data proof") and "if the stated assumptions hold" in last, last


# --- what a first user met (issue 27, item 8) ----------------------------------------------------
def test_a_model_file_given_as_the_certificate_is_a_one_line_usage_error(tmp_path, capsys):
    from checker._cli import main

    model = tmp_path / "model.pt"
    coils.save_checkpoint(model, coils.CoILSModel(coils.get_system("vanderpol"), coils.ModelConfig(
        hidden_f=(4,), hidden_u=(4,), hidden_v=(4,))), train_config=None, dataset={}, metrics={})
    assert main([str(model), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "expects the certificate .json" in err[0]
    assert "utf-8" not in err[0].lower() and "codec" not in err[0]


def test_another_system_names_what_differs(proven, tmp_path):
    folder = _copy(proven, tmp_path)
    result = replay(folder / "certificate.json", folder / "model.pt", saddle_system(a=0.6))
    assert not result.accepted and "(what differs: parameters)" in result.failures[0], result.failures
    assert "formula" not in result.failures[0] and "u_lim" not in result.failures[0]
