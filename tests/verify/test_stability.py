"""The ``stability`` check and the stability claim (verify/bounds/_equilibrium.py,
verify/checks/_stability.py, verify/certificate/_claim.py).

Closed-form systems with the all-zero model (V = eps_pd ||x||^2, u* = 0), so every true
equilibrium, Jacobian and decay rate is known exactly:

* ``shifted_system(a)``: ``xdot = -(x - a)``: the only equilibrium is a, with rate 1.
* ``linear_system(a, w)``: ``xdot = [[-a, w], [-w, -a]] x``: W = ||x||^2 decays at rate 2a.
* ``core_system``: stable far out, but ``xdot = 3x`` near the origin: the grid check certifies
  practical stability (the unstable core lies inside the excluded ball) and the origin is an
  unstable equilibrium, which must never be claimed asymptotically stable.
"""
from __future__ import annotations

from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings as hypothesis_settings, strategies as st

import coils
from grid_fixtures import core_system, linear_system, saddle_system, zero_model
from verify import certify
from verify.checks import _grid as grid_check_module
from verify.arithmetic._extract import model_spec
from verify.bounds._equilibrium import dyadic_box, krawczyk, newton_point
from verify import checks as registry
from verify.certificate import Certificate, CertificateError, Check, ClaimLevel, ExitCode, Term
from verify.checks._stability import closed_loop_jets, stability_check
from verify._settings import VerifySettings

SETTINGS = VerifySettings(grid_max_cells=2000)


@pytest.fixture(autouse=True)
def coarse_rollouts(monkeypatch):
    """The grid check's simulated basin (an estimate, not part of any claim) with RK4 step 0.1."""
    monkeypatch.setattr(grid_check_module, "BASIN_STEP", 0.1)


def shifted_system(a=(0.3, -0.2)) -> coils.System:
    """``xdot = -(x - a)`` on [-1, 1]^2: the equilibrium is a."""
    def rhs(x, u, m, p):
        return [-(x[0] - p["a0"]) + 0 * u[0], -(x[1] - p["a1"])]

    return coils.System(name="shifted", formula="xdot = -(x - a)", u_lim=(1.0,), rhs=rhs,
                        params={"a0": a[0], "a1": a[1]}, x_lb=(-1.0, -1.0), x_ub=(1.0, 1.0))


def run(system, settings=SETTINGS) -> Check:
    model = zero_model(system)
    return stability_check(model, model_spec(model), system, settings)


def test_krawczyk_encloses_the_true_equilibrium_off_the_origin():
    system = shifted_system((0.3, -0.2))
    model = zero_model(system)
    closed_loop = closed_loop_jets(model_spec(model), system)
    guess = newton_point(closed_loop, np.zeros(2))
    box = krawczyk(closed_loop, guess, 1e-6)
    assert box.proven and box.contraction < 1
    assert np.all(box.lo <= [0.3, -0.2]) and np.all([0.3, -0.2] <= box.hi)
    assert box.norm_upper >= np.hypot(0.3, 0.2)
    # a box around a point that is not an equilibrium is not proven to hold one
    assert not krawczyk(closed_loop, np.array([0.3 + 1e-3, -0.2]), 1e-6).proven


@hypothesis_settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3) | st.floats(-1e-5, 1e-5), min_size=1, max_size=4),
       st.floats(1e-9, 1e-2))
def test_the_krawczyk_box_holds_centre_plus_minus_radius_and_its_sides_are_exact(centre, radius):
    """Every side hi - lo of the box, computed in floats, is the exact (rational) difference, so
    ``equilibrium_box_width`` is exact; the box holds centre +- radius and is barely larger."""
    m = np.array(centre)
    lo, hi = dyadic_box(m, radius)
    for a, b, c in zip(lo, hi, m):
        assert Fraction(float(b - a)) == Fraction(float(b)) - Fraction(float(a))
        assert Fraction(float(a)) <= Fraction(float(c)) - Fraction(radius)
        assert Fraction(float(b)) >= Fraction(float(c)) + Fraction(radius)
    assert np.all(hi - lo <= 2 * radius + 8 * np.spacing(np.max(np.abs(m)) + radius))


def test_a_stable_linear_closed_loop_passes_at_a_rate_no_faster_than_the_true_one():
    check = run(linear_system(a=1.0, w=0.5))
    assert check.status == "pass", check.summary
    assert check.terms["equilibrium_norm"].value < 1e-5
    # W = ||x||^2 decays at rate exactly 2a = 2, so any proven beta (W <= e^{-2 beta t}) is <= 1
    assert 0 < check.terms["decay_rate"].value <= 1.0
    assert check.terms["ellipsoid_ball_radius"].value >= check.terms["excluded_radius"].value
    assert check.terms["decay_rate"].kind == "lower_bound" and check.terms["equilibrium_norm"].kind == "upper_bound"


@pytest.mark.parametrize("system", [core_system(0.015, 4.0), saddle_system()], ids=["unstable core", "saddle"])
def test_an_unstable_equilibrium_is_never_proven_stable(system):
    check = run(system)
    assert check.status == "fail"
    assert "not proven" in check.summary


def test_an_unstable_core_inside_the_excluded_ball_stays_a_practical_claim():
    """The grid check passes (Vdot > 0 only inside the excluded ball), and the origin is an
    unstable equilibrium: the certificate claims practical stability, never asymptotic."""
    system = core_system(0.015, 4.0)
    certificate = certify(zero_model(system), system, settings=SETTINGS, checks=["grid", "stability"])
    assert certificate.checks["grid"].status == "pass"
    assert certificate.claim.level == ClaimLevel.PRACTICAL
    assert "stability" in certificate.claim.limit
    assert certificate.exit_code() == ExitCode.FAIL  # stability is required by default
    grid_only = replace(certificate, required=("grid",))
    assert grid_only.exit_code() == ExitCode.PASS
    assert grid_only.exit_code(require_claim="practical") == ExitCode.PASS
    assert grid_only.exit_code(require_claim="asymptotic") == ExitCode.FAIL


def test_an_equilibrium_pushed_out_of_the_excluded_ball_is_never_claimed():
    system = shifted_system((0.3, 0.0))
    certificate = certify(zero_model(system), system, settings=SETTINGS, checks=["grid", "stability"])
    assert certificate.claim.level != ClaimLevel.ASYMPTOTIC
    assert certificate.checks["grid"].status != "pass"


def test_a_stable_system_is_claimed_asymptotically_stable_and_its_gates_apply():
    system = linear_system(a=1.0, w=0.5)
    certificate = certify(zero_model(system), system, settings=SETTINGS, checks=["grid", "stability"])
    assert certificate.required == ("grid", "stability")
    claim = certificate.claim
    assert claim.level == ClaimLevel.ASYMPTOTIC and claim.checks == ("grid", "stability")
    assert 0 < claim.area_fraction_lower <= claim.area_fraction <= 1
    assert certificate.exit_code() == ExitCode.PASS
    assert certificate.exit_code(require_claim="practical") == ExitCode.PASS
    assert certificate.exit_code(min_area=claim.area_fraction_lower) == ExitCode.PASS
    assert certificate.exit_code(min_area=min(1.0, claim.area_fraction_lower + 0.01)) == ExitCode.FAIL
    # the claim is part of the certificate, and a forged one is refused
    document = certificate.to_json()
    assert Certificate.from_json(document, claim_of=registry.claim_of).claim == claim
    document["claim"]["level"] = "practical"
    with pytest.raises(CertificateError, match="claim"):
        Certificate.from_json(document, claim_of=registry.claim_of)


def _check(name, status, **terms):
    return Check(name, status, {k: Term(v, "exact", "test") for k, v in terms.items()}, f"{name} {status}",
                 {"claim": f"{name} claim"})


GRID = dict(level=1.0, certified_area_fraction=0.5, certified_area_fraction_lower=0.4, excluded_radius=0.1)


@pytest.mark.parametrize("stability, level, limit", [
    (_check("stability", "pass", excluded_radius=0.1, equilibrium_norm=0.01), ClaimLevel.ASYMPTOTIC, ""),
    (_check("stability", "pass", excluded_radius=0.2, equilibrium_norm=0.01), ClaimLevel.PRACTICAL, "another ball"),
    (_check("stability", "fail", excluded_radius=0.1), ClaimLevel.PRACTICAL, "stability fail"),
    (None, ClaimLevel.PRACTICAL, "not run"),
])
def test_the_claim_ladder(stability, level, limit):
    checks = {"grid": _check("grid", "pass", **GRID)}
    if stability is not None:
        checks["stability"] = stability
    claim = registry.claim_of(checks)
    assert claim.level == level and limit in claim.limit
    assert claim.area_fraction == 0.5 and claim.area_fraction_lower == 0.4
    assert (claim.radius is None) == (level == ClaimLevel.ASYMPTOTIC)
    assert claim.meets("practical") and claim.meets("asymptotic") == (level == ClaimLevel.ASYMPTOTIC)


def test_the_strongest_rung_wins_over_a_larger_share_of_x():
    """A local-data pass on more of X than the grid check, and the grid check upgraded to
    convergence by the stability check: the claim is the asymptotic one. Without the upgrade the
    larger certified set wins; a claim under assumptions never beats one without."""
    stability = _check("stability", "pass", excluded_radius=0.1, equilibrium_norm=0.01)
    data = _check("local_data", "pass", **{**GRID, "certified_area_fraction_lower": 0.45})
    checks = {"grid": _check("grid", "pass", **GRID), "stability": stability, "local_data": data}
    claim = registry.claim_of(checks)
    assert claim.level == ClaimLevel.ASYMPTOTIC and claim.checks == ("grid", "stability")
    without = registry.claim_of({"grid": checks["grid"], "local_data": data})
    assert without.level == ClaimLevel.PRACTICAL and without.checks == ("local_data",)
    assumed = _check("local_data", "pass_under_assumptions", **{**GRID, "certified_area_fraction_lower": 0.45})
    assert registry.claim_of({"grid": checks["grid"], "local_data": assumed}).checks == ("grid",)


def test_no_region_no_claim_and_assumptions_never_meet_a_requirement():
    assert registry.claim_of({"grid": _check("grid", "fail", **GRID)}).level == ClaimLevel.NONE
    assumed = registry.claim_of({"local_data": _check("local_data", "pass_under_assumptions", **GRID,
                                                    decrease_area_fraction=0.9)})
    assert assumed.level == ClaimLevel.PRACTICAL and assumed.under_assumptions
    assert not assumed.meets("practical")
    # the claim's area is the certified set's, not the larger area where the data prove decrease
    assert assumed.area_fraction == assumed.area_fraction_lower == 0.4


def test_the_stability_figure_draws_the_certified_ellipsoid_and_nothing_without_one():
    from verify.report._figures import FigureInputs, ellipse_points, stability_figure

    p, centre = np.array([[2.0, 0.5], [0.5, 1.0]]), np.array([0.1, -0.2])
    boundary = ellipse_points(p, 0.3, centre)
    offsets = boundary - centre
    assert np.allclose(np.einsum("ki,ij,kj->k", offsets, p, offsets), 0.3)
    system = linear_system(a=1.0, w=0.5)
    model = zero_model(system)
    certificate = certify(model, system, settings=SETTINGS, checks=["stability"])
    inputs = FigureInputs(certificate, model, system, 21, 5, 1.0, 1, 1.0)
    assert stability_figure(inputs) is not None
    failed = certify(zero_model(saddle_system()), saddle_system(), settings=SETTINGS, checks=["stability"])
    assert stability_figure(FigureInputs(failed, model, saddle_system(), 21, 5, 1.0, 1, 1.0)) is None


def test_a_pass_writes_its_proof_file_hashed_in_its_details():
    """The stability proof (JSON data for coils-check), its SHA-256 in ``details.proof``."""
    import hashlib
    import json

    check = run(linear_system(a=1.0, w=0.5))
    assert check.status == "pass"
    data = check.attachments["proof.json"]
    assert hashlib.sha256(data).hexdigest() == check.details["proof"]["sha256"]
    proof = json.loads(data)
    assert proof["lyapunov"]["matrix"] == check.details["lyapunov_matrix"]
    assert proof["ellipsoid"]["level"] == check.terms["ellipsoid_level"].value
    assert len(proof["ellipsoid"]["cover"]["lo"]) == 8**2


def test_a_proven_ellipsoid_whose_link_fails_is_reported_as_proven():
    """E proven but not reaching the excluded ball: the check fails (its link is not proven), yet
    the report lists what E proves under "proven" and only the link under "not proven"."""
    from verify.checks._stability import _claims

    proven = "the true closed loop has exactly one equilibrium x_e ... is invariant"
    summary = (f"{proven}; only the link to the grid check's ball fails: the largest ball proven inside E has "
               "radius 0.01 < 0.05 (the excluded ball), and the decrease of V is refuted on 3 cells")
    claims = _claims(None, Check("stability", "fail", {}, summary, {"proven_locally": proven}, 0.0))
    assert len(claims.proven) == 1 and proven in claims.proven[0] and "only the link" not in claims.proven[0]
    assert len(claims.not_proven) == 1 and "link to the grid check's excluded ball" in claims.not_proven[0]
    assert proven not in claims.not_proven[0] and "refuted on 3 cells" in claims.not_proven[0]
    bare = _claims(None, Check("stability", "fail", {}, "no equilibrium proven", {}, 0.0))
    assert not bare.proven and bare.not_proven[0].endswith(": no equilibrium proven.")
