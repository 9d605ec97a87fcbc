"""The sufficient condition of Theorem 2 (Min, Richards, Azizan 2023).

If ``(L_f + L_f*) delta + e < alpha eps_pd r^2 / M_r`` then the true Vdot < 0 on X minus the ball
N_r; a true trajectory reaches N_r if it stays in X (an invariant set inside X, such as the grid
check's certified sublevel set, is what guarantees that). ``L_f*`` is needed on {||x|| >= r - delta} x U and ``M_r`` on X minus N_r, so both
shrink as r grows; the condition is checked at the requested r and at log-spaced radii up to
the half-width of X to find r_star, the smallest tried radius for which it holds.

The left side is an upper bound when every term is an upper bound (or exact); the right side is
a lower bound whenever M_r, the only bound in it, is an upper bound (alpha, eps_pd and r are
exact). The check passes only when both are bounds; with a stated assumption or an estimate among
the terms it can at best be inconclusive.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from verify.arithmetic._interval import round_down, round_up
from verify.certificate._numbers import said
from verify.certificate._result import Term

SOUND_KINDS = ("upper_bound", "exact")


@dataclass(frozen=True)
class ConditionResult:
    """LHS, RHS, whether it holds, and whether the terms allow a proof (``sound``: every term a
    bound or exact) or a proof under the user's stated assumptions (``assumed``: bounds, exact
    values and assumptions, at least one assumption)."""

    lhs: Term
    rhs: Term
    holds: bool
    sound: bool
    missing: tuple[str, ...] = ()
    assumed: bool = False

    @property
    def ratio(self) -> float:
        """LHS / RHS, rounded up (an upper bound where LHS and RHS are bounds)."""
        return float(round_up(self.lhs.value / self.rhs.value)) if self.rhs.value else math.inf


def condition(L_f: Term, L_f_star: Term, delta: Term, e: Term, M_r: Term,
              alpha: float, eps_pd: float, r: float) -> ConditionResult:
    """Evaluate Theorem 2's condition with outward rounding."""
    terms = (L_f, L_f_star, delta, e, M_r)
    if any(t.value is None for t in terms):
        missing = [name for name, t in zip(("L_f", "L_f*", "delta", "e", "M_r"), terms) if t.value is None]
        nan = Term(math.inf, "estimate", f"not computable: {', '.join(missing)} unavailable")
        return ConditionResult(nan, Term(0.0, "estimate", nan.method), False, False, tuple(missing))
    sound = all(t.kind in SOUND_KINDS for t in terms)
    assumed = not sound and all(t.kind in SOUND_KINDS + ("assumption",) for t in terms)
    lhs = float(round_up(round_up(round_up(L_f.value + L_f_star.value) * delta.value) + e.value))
    rhs = float(round_down(round_down(alpha * eps_pd * r * r) / M_r.value)) if M_r.value > 0 else math.inf
    kind_l = "upper_bound" if sound or assumed else "estimate"
    kind_r = "lower_bound" if M_r.kind in SOUND_KINDS else "estimate"  # only M_r is not exact in it
    under = " (a bound if the stated assumptions hold)" if assumed else ""
    return ConditionResult(
        Term(lhs, kind_l, "(L_f + L_f*) delta + e, rounded up" + under),
        Term(rhs, kind_r, f"alpha eps_pd r^2 / M_r at r = {said(r, 'exact')}, rounded down"),
        holds=lhs < rhs, sound=sound, assumed=assumed)


def candidate_radii(r: float, half_width: float, count: int) -> np.ndarray:
    """Log-spaced radii from r / 10 to the half-width of X, including r itself."""
    low = max(min(r / 10, half_width / 100), 1e-6)
    return np.unique(np.concatenate([np.geomspace(low, half_width, count), [r]]))
