"""Numbers in sentences err on their proven side (docs/design.md, "Numbers in sentences").

:func:`verify.certificate.said` prints an upper bound rounded up, a lower bound rounded down, an
exact value exactly; and every sentence of every bundled certificate (the claim, each check's
summary and claim, the report's proven and not-proven statements) is parsed number by number and
each number compared with the term it states, on the side the proof allows. A number that no
pattern accounts for fails the test, so a new sentence cannot print an unchecked number.
"""
from __future__ import annotations

import decimal
import math
import re
from pathlib import Path

import pytest
from hypothesis import given, strategies as st

from verify import checks as registry
from verify.certificate import Certificate, said

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = sorted(ROOT.glob("reports/*/certificate.json")) + sorted(ROOT.glob("reports/*/trained/certificate.json"))

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


# --- the formatter ----------------------------------------------------------------------------------
@given(finite, st.integers(1, 8))
def test_an_upper_bound_is_printed_rounded_up_and_a_lower_bound_rounded_down(value, digits):
    exact = decimal.Decimal(value)
    assert decimal.Decimal(said(value, "upper_bound", digits)) >= exact
    assert decimal.Decimal(said(value, "lower_bound", digits)) <= exact


@given(finite)
def test_an_exact_value_is_printed_exactly(value):
    assert float(said(value, "exact")) == value
    assert float(said(value, "assumption")) == value


@given(st.floats(0.0, 1.0))
def test_shares_are_printed_on_their_side_with_one_decimal(value):
    exact = 100 * decimal.Decimal(value)
    upper, lower = said(value, "upper_bound", percent=True), said(value, "lower_bound", percent=True)
    small = 0 < exact < decimal.Decimal("0.1")  # two significant digits, never "0.0%"
    tiny = r"0\.0{0,3}[1-9]\d?%|[1-9](\.\d)?e-\d+%"  # two significant digits; scientific below 0.0001%
    assert upper.endswith("%") and (re.fullmatch(tiny, lower) if small else re.fullmatch(r"\d+\.\d%", lower))
    assert decimal.Decimal(upper[:-1]) >= exact >= decimal.Decimal(lower[:-1])
    estimate = decimal.Decimal(said(value, "estimate", percent=True)[:-1])
    assert abs(estimate - exact) <= (exact / 20 if small else decimal.Decimal("0.05"))
    assert (decimal.Decimal(lower[:-1]) > 0) == (exact > 0)  # a positive share is never printed as 0


def test_a_small_share_is_not_printed_as_zero():
    """The trained unicycle's E: a lower bound of 2.18778e-05 of X."""
    assert said(2.18778e-05, "lower_bound", percent=True) == "0.0021%"
    assert said(2.18778e-05, "upper_bound", percent=True) == "0.0022%"
    assert said(0.0, "lower_bound", percent=True) == "0.0%" and said(0.001, "lower_bound", percent=True) == "0.1%"
    # the cart-pole's E: about 1.4e-19 of X, once printed "0.000000000000000014%"
    assert said(1.4e-19, "estimate", percent=True) == "1.4e-17%"
    assert said(1.44e-19, "lower_bound", percent=True) == "1.4e-17%" and said(1.41e-19, "upper_bound", percent=True) == "1.5e-17%"
    assert said(1e-6, "estimate", percent=True) == "0.00010%" and said(9.9e-7, "estimate", percent=True) == "9.9e-05%"


def test_the_cases_of_the_review():
    """The pendulum's ||x_e|| bound, E's level and extent, the decay rate, the unicycle's ball."""
    assert said(0.0150221, "upper_bound") == "0.01503"   # was printed 0.015
    assert said(0.4122348, "upper_bound") == "0.4123"    # was 0.412
    assert said(0.014881, "lower_bound") == "0.01488"    # was 0.0149
    assert said(0.0145648, "lower_bound") == "0.01456"   # was 0.0146
    assert said(0.0700173, "exact") == "0.0700173"       # was 0.07002
    assert said(None, "upper_bound") == "n/a" and said(math.inf, "upper_bound") == "∞"


# --- every bundled sentence ---------------------------------------------------------------------------
NUM = r"(-?\d+(?:\.\d+)?(?:e[+-]\d+)?)"


def _terms(certificate: Certificate) -> dict[str, float]:
    """Every term as check.term, plus the claim's shares."""
    values = {f"{c}.{t}": term.value for c, check in certificate.checks.items() for t, term in check.terms.items()}
    values["claim.area"] = certificate.claim.area_fraction
    values["claim.area_lower"] = certificate.claim.area_fraction_lower
    return values


def _levels(certificate: Certificate) -> set[float]:
    return {certificate.value(d.name, d.region.level_term) for d in registry.region_checks()
            if d.name in certificate.checks} - {None}


def _rules(certificate: Certificate):
    """(pattern, rule): each pattern's number ``p`` as printed, and whether it is on the side of the
    term it states that the proof allows (bounds outward, levels and radii exactly)."""
    t = _terms(certificate)
    get = lambda name: t.get(name)
    levels = _levels(certificate)
    radii = {get(f"{c}.excluded_radius") for c in certificate.checks} | {get("stability.driven_radius")}
    estimates = {f"{c}.{n}" for c, check in certificate.checks.items() for n, term in check.terms.items()
                 if term.kind == "estimate"}
    near = lambda name, p: abs(p - get(name)) <= 5e-4 * abs(p)  # an estimate is printed to nearest
    upper = lambda name: (lambda p: get(name) is not None and (p >= get(name) or name in estimates and near(name, p)))
    lower = lambda name: (lambda p: get(name) is not None and (p <= get(name) or name in estimates and near(name, p)))
    equal = lambda name: (lambda p: p == get(name))
    near_percent = lambda *names: (lambda p: any(get(n) is not None and abs(p - 100 * get(n)) <= 0.05 + 1e-9
                                                 for n in names))
    return [
        (r"\{V <= " + NUM + r"\}", lambda p: p in levels),
        (r"\|\|x_e\|\| <= " + NUM, upper("stability.equilibrium_norm")),
        (r"box of side " + NUM, equal("stability.equilibrium_box_width")),
        (r"\(x - x_e\)\^T P \(x - x_e\) <= " + NUM, equal("stability.ellipsoid_level")),
        (r"\|x_i - x_e,i\| <= " + NUM, upper("stability.ellipsoid_extent")),
        (r"with k = " + NUM, lambda p: get("stability.decay_rate") is not None and p <= 2 * get("stability.decay_rate")),
        (r"proven inside E has radius " + NUM, lower("stability.ellipsoid_ball_radius")),
        (r"< " + NUM + r" \(the excluded ball\)", equal("stability.excluded_radius")),
        (r"\|\|x\|\| <= " + NUM, lambda p: p in radii),
        (NUM + r" <= \|\|x\|\| <= ", lambda p: p in radii),
        (r"decrease proven on at least " + NUM + "%", lambda p: p <= 100 * get("local_data.decrease_area_fraction")),
        (r"about " + NUM + "% of X", near_percent("grid.certified_area_fraction", "claim.area")),
        (r" on " + NUM + "% of X", near_percent("claim.area")),
        (r"at least " + NUM + "%", lambda p: p <= 100 * get("claim.area_lower")),
        (r"r = " + NUM, equal("theorem2.r")),
        (r"LHS (?:= )?" + NUM, upper("theorem2.lhs")),
        (r"LHS is about " + NUM + r" \(an estimate", lambda p: "theorem2.lhs" in estimates and near("theorem2.lhs", p)),
        (r"RHS (?:= )?" + NUM, lower("theorem2.rhs")),
        (r"ratio " + NUM, upper("theorem2.ratio")),
        (r"is " + NUM + " times the computed RHS", upper("theorem2.ratio")),
        (r"e = " + NUM + r" \(an upper bound\)", lambda p: "theorem2.e" not in estimates and upper("theorem2.e")(p)),
        (r"e = " + NUM + r" \(its double-precision value, an estimate\)",
         lambda p: "theorem2.e" in estimates and near("theorem2.e", p)),
        (r"radius up to " + NUM, equal("local_data.excluded_radius")),
        (r"at level " + NUM + r" <= ", lambda p: get("grid.inner_level") is not None and p <= get("grid.inner_level")),
        (NUM + r" \(an upper bound of V on the excluded ball\)", equal("grid.inner_level")),
        (r"where V <= " + NUM, upper("grid.counterexample_level")),
        (r"while V >= " + NUM + " at a point of the ball", lower("grid.inner_level_lower")),
        (r"\b(\d+) cells\b", lambda p: p == int(p) >= 0),  # counts of cells: exact integers
        (r"eigenvalues " + NUM + ", an estimate", lambda p: abs(p - get("stability.spectral_abscissa")) <= 5e-4 * abs(p)),
        (r"about " + NUM + " times", lambda p: p > 0),  # a ratio of two recorded values, said to be approximate
        (r"would be " + NUM + r" \(an estimate\)", lambda p: p > 0),
        (r"LHS about " + NUM + " at r", lambda p: abs(p - get("theorem2.lhs_with_sampled_values")) <= 5e-4 * abs(p)),
    ]


#: Digits that are names, not numbers.
_NAMES = re.compile(r"Theorem \d|W\(x\(0\)\)|\^2|²|x_e,i|g_[fuV]|L_f\*?|\bN_r\b|eps_\w+|\(1 \+ L_u\^2\)"
                    r"|\(0(?:, u\*\(0\))?\) = 0"  # V(0) = 0 and f_hat(0, u*(0)) = 0: zero by construction
                    r"|[<>]=? 0(?![.\d])")  # the sign conditions: Vdot < 0


def _sentences(certificate: Certificate) -> list[str]:
    claim = certificate.claim
    found = [claim.statement, claim.line]
    for name, check in certificate.checks.items():
        found += [check.summary, str(check.details.get("claim") or "")]
        definition = registry.definition(name)
        if definition is not None:
            claims = definition.claims(certificate, check)
            found += list(claims.proven) + list(claims.not_proven)
    return [s for s in found if s]


def _unchecked(certificate: Certificate, text: str) -> list[str]:
    """The numbers of ``text`` on the wrong side of what they state, and those no rule knows."""
    wrong = []
    for pattern, holds in _rules(certificate):
        for match in re.finditer(pattern, text):
            if not holds(float(match.group(1))):
                wrong.append(f"{match.group(0)!r} in {text!r}")
        text = re.sub(pattern, lambda m: m.group(0).replace(m.group(1), "#"), text)
    rest = _NAMES.sub("", text)
    return wrong + [f"unchecked number {m.group(0)!r} in {rest!r}" for m in re.finditer(r"\d+(?:\.\d+)?", rest)]


@pytest.mark.parametrize("path", BUNDLED, ids=lambda p: str(p.relative_to(ROOT / "reports").parent))
def test_every_number_of_every_bundled_sentence_is_on_its_proven_side(path):
    certificate = Certificate.read(path, claim_of=registry.claim_of)
    problems = [p for text in _sentences(certificate) for p in _unchecked(certificate, text)]
    assert not problems, "\n".join(problems)


def test_the_check_finds_a_number_rounded_to_nearest():
    """A sentence that prints ||x_e|| rounded to nearest, as before, is caught."""
    certificate = Certificate.read(ROOT / "reports/pendulum/certificate.json", claim_of=registry.claim_of)
    norm = certificate.value("stability", "equilibrium_norm")
    assert _unchecked(certificate, f"x_e (||x_e|| <= {norm:.3g})") != []
    assert _unchecked(certificate, f"x_e (||x_e|| <= {said(norm, 'upper_bound')})") == []
    assert _unchecked(certificate, "reaches the ball ||x|| <= 0.3, and 17 more") != []
