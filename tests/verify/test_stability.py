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

import json
from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings as hypothesis_settings, strategies as st

import coils
from grid_fixtures import core_system, fragile_system, linear_system, saddle_system, shear_system, zero_model
import verify
from verify import certify
from verify.checks import _grid as grid_check_module
from verify.arithmetic._extract import model_spec
from verify.bounds._equilibrium import (COVER_BOXES, COVER_SPLITS, CertifiedEllipsoid, EquilibriumBox,
                                        QuadraticLyapunov, boxes_inside_ellipsoid, cover_splits, dyadic_box,
                                        ellipsoid_share_lower, krawczyk, newton_point, quantized)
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


def _linear(a: list[list[float]]) -> coils.System:
    """``xdot = A x`` on [-1, 1]^2."""
    def rhs(x, u, m, p):
        return [a[0][0] * x[0] + a[0][1] * x[1] + 0 * u[0], a[1][0] * x[0] + a[1][1] * x[1]]

    return coils.System(name="linear", formula="xdot = A x", u_lim=(1.0,), rhs=rhs, params={},
                        x_lb=(-1.0, -1.0), x_ub=(1.0, 1.0))


def _krawczyk_of(system: coils.System):
    return krawczyk(closed_loop_jets(model_spec(zero_model(system)), system), np.zeros(2), 1e-6)


def test_krawczyk_sets_the_preconditioners_entries_below_a_millionth_of_its_largest_to_zero():
    """Their leading digits are LAPACK's noise, which differs between CPUs (the proof file's Y must
    not); with Y = -I the box is proven all the same."""
    box = _krawczyk_of(_linear([[-1.0, 1e-9], [0.0, -1.0]]))
    assert box.proven and box.preconditioner.tolist() == [[-1.0, 0.0], [0.0, -1.0]]


def test_krawczyk_proves_the_equilibrium_of_a_system_whose_states_differ_in_scale_by_1e7():
    """Y = diag(-1e-7, -1): its small entry is needed, and Y as LAPACK gives it is tried."""
    box = _krawczyk_of(_linear([[-1e7, 0.0], [0.0, -1.0]]))
    assert box.proven and box.contraction < 1
    assert box.preconditioner[0, 0] == -1e-7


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


def test_the_cover_of_e_keeps_eight_boxes_a_side_up_to_four_states_and_its_box_count_beyond():
    """Up to four states (every bundled system) the cover is 8^n boxes, as it always was; from five
    on the most boxes a side whose count stays within 8^4 (8^6 = 262,144 boxes ran for 20 minutes)."""
    assert [cover_splits(n) for n in range(1, 5)] == [COVER_SPLITS] * 4
    for n in range(5, 13):
        k = cover_splits(n)
        assert k ** n <= COVER_BOXES and (k == 1 or (k + 1) ** n > COVER_BOXES), n
    assert cover_splits(6) == 4


def chain_system(n: int) -> coils.System:
    """``xdot_i = -x_i + x_{i+1} / 2`` on [-1, 1]^n (u unused): stable, equilibrium 0."""
    def rhs(x, u, m, p):
        return [-x[i] + 0.5 * x[i + 1] + 0 * u[0] for i in range(n - 1)] + [-x[n - 1] + 0 * u[0]]

    return coils.System(name=f"chain{n}", formula="xdot_i = -x_i + x_(i+1) / 2", u_lim=(1.0,), rhs=rhs,
                        x_lb=(-1.0,) * n, x_ub=(1.0,) * n)


def test_a_six_state_stable_loop_is_proven_on_a_cover_of_at_most_cover_boxes():
    check = run(chain_system(6))
    assert check.status == "pass", check.summary
    proof = json.loads(check.attachments["proof.json"])
    assert len(proof["ellipsoid"]["cover"]["lo"]) == cover_splits(6) ** 6
    assert check.terms["ellipsoid_ball_radius"].value >= check.terms["excluded_radius"].value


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
    # of the two asymptotic sets, {V <= c} linked to E and E itself, the larger certified share leads
    shares = {("grid", "stability"): certificate.checks["grid"].terms["certified_area_fraction_lower"].value,
              ("stability",): certificate.checks["stability"].terms["ellipsoid_area_fraction_lower"].value}
    assert claim.level == ClaimLevel.ASYMPTOTIC and claim.checks == max(shares, key=shares.get)
    assert claim.area_fraction_lower == max(shares.values())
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
    (_check("stability", "pass", excluded_radius=0.1, equilibrium_norm=0.01, driven_radius=0.1), ClaimLevel.ASYMPTOTIC,
     ""),
    (_check("stability", "pass", excluded_radius=0.2, equilibrium_norm=0.01, driven_radius=0.2), ClaimLevel.PRACTICAL,
     "another ball"),
    (_check("stability", "pass", excluded_radius=0.1, equilibrium_norm=0.01), ClaimLevel.PRACTICAL, "stability pass"),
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
    stability = _check("stability", "pass", excluded_radius=0.1, equilibrium_norm=0.01, driven_radius=0.1)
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

    check = run(linear_system(a=1.0, w=0.5))
    assert check.status == "pass"
    data = check.attachments["proof.json"]
    assert hashlib.sha256(data).hexdigest() == check.details["proof"]["sha256"]
    proof = json.loads(data)
    assert proof["lyapunov"]["matrix"] == check.details["lyapunov_matrix"]
    assert proof["ellipsoid"]["level"] == check.terms["ellipsoid_level"].value
    assert len(proof["ellipsoid"]["cover"]["lo"]) == 8**2


def test_an_unlinked_ellipsoid_around_an_equilibrium_outside_the_ball_fails():
    """x_e = (0.6, 0), outside the excluded ball of radius 0.2, and E (inside X, so within 0.4 of
    x_e) cannot contain that ball: E is proven (and said so under "proven"), but the check
    fails, so it gates the exit code."""
    from verify.checks._stability import _claims

    system = shifted_system((0.6, 0.0))
    settings = replace(SETTINGS, excluded_fraction=0.2)
    certificate = certify(zero_model(system), system, settings=settings, checks=["stability"])
    check = certificate.checks["stability"]
    assert "link_not_proven" in check.details and check.status == "fail" and "x_e is not proven inside the excluded ball" in check.summary
    assert certificate.claim.level == ClaimLevel.NONE and certificate.exit_code() == ExitCode.FAIL
    claims = _claims(certificate, check)
    assert "locally exponentially stable" in claims.proven[0]
    assert claims.not_proven[0].endswith(f"{check.summary.split('; but ', 1)[-1]}.")


def test_a_spent_shell_budget_leaves_the_check_inconclusive_and_e_unclaimed(monkeypatch):
    """The fragile system's shell, its budget spent before the decrease is decided: E is proven
    (and said so under "proven"), but a spent budget is never a pass: inconclusive, no claim."""
    from types import SimpleNamespace

    from verify.checks import _stability
    from verify.checks._stability import _claims

    spent = SimpleNamespace(proven=False, out_of_time=True, cell_budget_spent=False, cells_evaluated=5,
                            state_counts={"decrease": 0, "fail": 0, "unknown": 5, "excluded": 0})
    monkeypatch.setattr(_stability, "shell_cells", lambda *args, **kwargs: spent)
    system = fragile_system(0.03)
    certificate = certify(zero_model(system), system, settings=SETTINGS, checks=["stability"])
    check = certificate.checks["stability"]
    assert check.status == "inconclusive" and "the time budget was spent" in check.summary
    assert certificate.claim.level == ClaimLevel.NONE and certificate.exit_code() == ExitCode.INCONCLUSIVE
    claims = _claims(certificate, check)
    assert "locally exponentially stable" in claims.proven[0]
    assert "E's link to the grid check's ball is not proven" in claims.not_proven[0]
    assert "locally exponentially stable" not in claims.not_proven[0]


def test_a_proven_ellipsoid_whose_link_fails_passes_and_says_only_the_link_fails():
    """E proven, its ball smaller than the excluded ball and the shell between them refuted (the
    fragile system: stable only within 0.03 of the origin): the check passes on E, reports no
    driven ball, and the report lists E under "proven" and only the link under "not proven"; the
    claim is asymptotic on E (x_e = 0 lies in the excluded ball), and coils-check's proof file
    records no driven ball."""
    import json
    from verify.checks._stability import _claims

    system = fragile_system(0.03)
    certificate = certify(zero_model(system), system, settings=SETTINGS, checks=["stability"])
    check = certificate.checks["stability"]
    assert check.status == "pass" and "driven_radius" not in check.terms
    assert check.terms["ellipsoid_ball_radius"].value < check.terms["excluded_radius"].value
    assert "its link to the grid check's ball is not proven" in check.summary and "refuted on" in check.summary
    assert json.loads(check.attachments["proof.json"])["balls"]["driven_radius"] is None
    claims = _claims(certificate, check)
    assert len(claims.proven) == 1 and "locally exponentially stable" in claims.proven[0]
    assert "link" not in claims.proven[0] and "refuted on" not in claims.proven[0]
    assert len(claims.not_proven) == 1 and "link to the grid check's excluded ball" in claims.not_proven[0]
    assert "refuted on" in claims.not_proven[0]
    assert certificate.claim.level == ClaimLevel.ASYMPTOTIC and certificate.claim.checks == ("stability",)
    assert 0 < certificate.claim.area_fraction_lower < 0.01
    bare = _claims(None, Check("stability", "fail", {}, "no equilibrium proven", {}, 0.0))
    assert not bare.proven and bare.not_proven[0].endswith(": no equilibrium proven.")


# --- E as a rung of the claim ladder ------------------------------------------------------------

def _thin_box(centre, radius=1e-9) -> EquilibriumBox:
    centre = np.asarray(centre, float)
    return EquilibriumBox(centre - radius, centre + radius, True, 0.5, centre, np.eye(len(centre)))


def _exact_quadratic(p: np.ndarray, d: np.ndarray) -> Fraction:
    return sum(Fraction(float(p[i, j])) * Fraction(float(d[i])) * Fraction(float(d[j]))
               for i in range(len(d)) for j in range(len(d)))


@pytest.mark.parametrize("seed", range(4))
def test_a_box_proven_inside_e_has_every_vertex_inside_for_every_x_e(seed):
    """W is convex, so its largest value over ``box - X`` (X the Krawczyk box) is at a vertex: every
    box :func:`boxes_inside_ellipsoid` accepts has W <= rho there, exactly (fractions); and boxes
    well inside are accepted (the enclosure is not vacuous)."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(2, 2))
    p = q @ q.T + 0.5 * np.eye(2)
    krawczyk_box = _thin_box(rng.normal(scale=0.01, size=2), 1e-3)
    centres = rng.uniform(-1.5, 1.5, (400, 2))
    half = rng.uniform(1e-3, 0.2, (400, 2))
    accepted = boxes_inside_ellipsoid(p, krawczyk_box, 1.0, centres - half, centres + half)
    for k in np.flatnonzero(accepted):
        for corner in range(4):
            pick = (corner >> np.arange(2)) & 1
            d_hi, d_lo = centres[k] + half[k] - krawczyk_box.lo, centres[k] - half[k] - krawczyk_box.hi
            assert _exact_quadratic(p, np.where(pick, d_hi, d_lo)) <= 1
    tiny = boxes_inside_ellipsoid(p, krawczyk_box, 1.0, krawczyk_box.lo[None] - 1e-3, krawczyk_box.hi[None] + 1e-3)
    assert tiny.all()


@pytest.mark.parametrize("n, seed", [(2, 0), (2, 1), (3, 2)])
def test_the_share_of_x_in_e_is_bounded_below_and_close_to_its_exact_value(n, seed):
    """The lower bound of E's share of X is at most the exact volume of the ellipsoid over X's
    (``omega_n rho^(n/2) / sqrt(det P)``, E inside X) and within a few cells' layer of it."""
    from math import gamma, pi

    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, n))
    p = quantized(q @ q.T + np.eye(n), 6)
    lyapunov = QuadraticLyapunov.prove(p)
    box = _thin_box(np.zeros(n))
    rho = 0.5 / float(np.max(lyapunov.extent_unit)) ** 2  # E's bounding box within [-0.5, 0.5]^n
    ellipsoid = CertifiedEllipsoid(lyapunov, rho, 0.1, 0.0)
    x_lb, x_ub = -np.ones(n), np.ones(n)
    exact = pi ** (n / 2) / gamma(n / 2 + 1) * rho ** (n / 2) / np.sqrt(np.linalg.det(p)) / 2.0 ** n
    lower = ellipsoid_share_lower(ellipsoid, box, x_lb, x_ub)
    assert lower <= exact
    assert lower >= (0.97 if n == 2 else 0.8) * exact
    # an X that cuts E, the positive orthant of volume 1: only the cells inside it count
    cut = ellipsoid_share_lower(ellipsoid, box, np.zeros(n), x_ub)
    assert 0 < cut < lower * 2 ** n


def test_an_ellipsoid_that_may_not_hold_the_origin_claims_no_ball_and_replays(tmp_path):
    """x_e = (0.8, 0) inside the excluded ball (radius 0.9), E inside X so within 0.2 of x_e: no
    ball around the origin lies in E, so none is claimed (a radius 0 would claim the origin in E,
    which coils-check refuses) and no shell is tried; E itself is proven, the claim rests on it,
    and coils-check replays it."""
    from checker._stability import replay_stability

    system = shifted_system((0.8, 0.0))
    settings = replace(SETTINGS, excluded_fraction=0.9)
    coils.save_checkpoint(tmp_path / "model.pt", zero_model(system), train_config=None, dataset={}, metrics={})
    certificate = verify.certify_file(tmp_path / "model.pt", system=system, checks=["stability"], workers=1,
                                      settings=settings)
    check = certificate.checks["stability"]
    assert check.status == "pass" and "shell_cells" not in check.details, check.summary
    assert check.terms["ellipsoid_ball_radius"].value is None and check.terms["ellipsoid_extent"].value <= 0.2
    assert "no ball around the origin is proven inside E" in check.details["link_not_proven"]
    assert certificate.claim.level == ClaimLevel.ASYMPTOTIC and certificate.claim.checks == ("stability",)
    certificate.write(tmp_path / "certificate.json")
    replayed = replay_stability(tmp_path / "certificate.json", tmp_path / "model.pt", system, needs="alone")
    assert not replayed.failures, replayed.failures


def test_a_hurwitz_loop_whose_lyapunov_function_fails_is_claimed_on_its_ellipsoid():
    """The grid check is refuted (V = eps ||x||^2 increases on part of X), and the stability check
    proves E around the origin: the claim is asymptotic on E, resting on the stability check
    alone, says why no larger set holds, and the exit code still fails (the grid check is
    required)."""
    system = shear_system()
    certificate = certify(zero_model(system), system, settings=SETTINGS, checks=["grid", "stability"])
    assert certificate.checks["grid"].status == "fail" and certificate.checks["stability"].status == "pass"
    claim, terms = certificate.claim, certificate.checks["stability"].terms
    assert claim.level == ClaimLevel.ASYMPTOTIC and claim.checks == ("stability",) and claim.radius is None
    assert claim.area_fraction_lower == terms["ellipsoid_area_fraction_lower"].value > 0.1
    assert terms["ellipsoid_area_fraction_lower"].kind == "lower_bound"
    assert claim.area_fraction_lower <= claim.area_fraction <= 1
    assert claim.statement.startswith("every true trajectory starting in the ellipsoid E")
    assert "region of attraction" in claim.statement and claim.limit.startswith("no larger set: grid: ")
    assert certificate.exit_code() == ExitCode.FAIL
    assert replace(certificate, required=("stability",)).exit_code(require_claim="asymptotic") == ExitCode.PASS
    assert Certificate.from_json(certificate.to_json(), claim_of=registry.claim_of).claim == claim


STABLE = dict(excluded_radius=0.1, equilibrium_norm=0.01, ellipsoid_area_fraction=0.2,
              ellipsoid_area_fraction_lower=0.15, driven_radius=0.1)


def _unlinked() -> Check:
    check = _stable()
    return replace(check, terms={k: v for k, v in check.terms.items() if k != "driven_radius"})


def _stable(status="pass", **terms) -> Check:
    check = _check("stability", status, **{**STABLE, **terms})
    return replace(check, details={**check.details, "attraction_claim": "E attracts"})


@pytest.mark.parametrize("grid, stability, checks, lower, limit", [
    (_check("grid", "fail", **GRID), _stable(), ("stability",), 0.15, "no larger set: grid: grid fail"),
    (_check("grid", "pass", **GRID), _stable(excluded_radius=0.2), ("stability",), 0.15,
     "grid proves a larger set only practically stable"),
    (_check("grid", "pass", **GRID), _stable(), ("grid", "stability"), 0.4, ""),
    (_check("grid", "pass", **GRID), _unlinked(), ("stability",), 0.15,
     "grid proves a larger set only practically stable (stability: stability pass)"),
    (_check("grid", "pass", **GRID), _stable(ellipsoid_area_fraction_lower=0.5), ("stability",), 0.5, ""),
    (_check("grid", "fail", **GRID), _stable(equilibrium_norm=0.11), (), None,
     "grid: grid fail; stability: its equilibrium is not proven inside the excluded ball"),
    (_check("grid", "fail", **GRID), _stable(status="fail"), (), None, "grid fail"),
    (_check("grid", "fail", **GRID), replace(_stable(), details={}), (), None,
     "stability: it states no set in the region of attraction"),
])
def test_e_is_a_rung_of_the_ladder_where_no_larger_set_certifies(grid, stability, checks, lower, limit):
    """E leads where no region check's set is asymptotic on a larger share; never where x_e lies
    outside the excluded ball, the check failed, or it states no set."""
    claim = registry.claim_of({"grid": grid, "stability": stability})
    assert claim.checks == checks and claim.area_fraction_lower == lower
    assert claim.level == (ClaimLevel.ASYMPTOTIC if checks else ClaimLevel.NONE)
    assert limit in claim.limit


def test_proposals_carry_no_negative_zero():
    """A proposal's zero has no sign (LAPACK's -0.0 at a structural zero of Y would change a proof
    file's bytes between CPUs); other values keep theirs, rounded to the digits asked for."""
    values = np.array([[-0.0, -1.23456789e-7], [2.0, -0.0]])
    for symmetric in (True, False):
        rounded = quantized(values, 6, symmetric)
        assert not np.signbit(rounded[rounded == 0.0]).any()
    assert quantized(values, 6, symmetric=False)[0, 1] == -1.23457e-7
