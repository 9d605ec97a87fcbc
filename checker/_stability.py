"""Replay a certificate's stability proof without trusting the prover.

For the true closed loop ``F(x) = f(x, u*(x))``, with J(B) the checker's enclosure of F's Jacobian
over a box B (:mod:`checker._jet`) and ``W(x) = (x - x_e)^T P (x - x_e)``, a passed ``stability``
check claims (docs/design.md section 6.9) what the checker establishes from the proof file
``NAME.stability.proof.json`` (every number in it a claim, proven here or refused):

1. **Krawczyk** (Krawczyk 1969; Moore 1977): m in the box X and, for the float matrix Y,
   ``K(X) = m - Y F(m) + (I - Y J(X)) (X - m)`` inside the interior of X; then F has exactly one
   zero x_e in X.
2. **P**: exactly symmetric and positive definite; ``P - s_i e_i e_i^T`` positive definite, so
   ``|x_i - x_e,i| <= sqrt(rho / s_i)`` on ``E = {W <= rho}``; ``l I - P`` positive definite, so
   ``lambda_max(P) < l``.
3. **Decrease** (Lyapunov's quadratic function of the linearisation, made quantitative): the
   cover's boxes tile a box holding E's bounding box (for every x_e in X), and on each of them
   ``-(A^T P + P A) - 2 beta P`` is positive definite for every A in J(box) (on its vertex
   matrices in the plane, where the condition, affine in A, is decided there; on the interval
   matrix beyond). By the mean value along the segment from x_e, ``Wdot <= -2 beta W`` on E.
4. **Balls**: ``l (r' + ||x_e||)^2 <= rho`` puts the driven ball ``||x|| <= r'`` in E (and the
   same for the claimed ``ellipsoid_ball_radius``, where one is claimed); r' is at most the grid check's excluded
   radius r, the same ball in both checks, and where ``r' < r`` the true ``Vdot < 0`` on every box
   of a cover of the shell ``r' <= ||x|| <= r`` (split as in the grid replay).
5. **E's share of X**: the cells of the proof's k^n grid that lie in X and whose every vertex of
   ``cell - X`` (the Krawczyk box) gives ``W <= rho`` (W is convex, so its largest value on a box
   is at a vertex) lie in E for every x_e; their volume over X's, in exact integers, is at least
   the certificate's lower bound of E's share (and of the claim's, where the claim rests on E).
6. **The certificate's terms** are these: its level, radii, P and box are the proof's, and its
   bounds (``||x_e||``, the box's side, E's extent, the rate) hold for the proven values.
"""
from __future__ import annotations

import json
import re
from fractions import Fraction
from pathlib import Path

import numpy as np

from checker._arith import I, matmul, positive_definite, printed, sqrt, stack
from checker._model import Model
from checker._tiling import volume
from checker._replay import (Rejected, Replay, covers, exact_number, inside_ball, load_inputs, meets_ball,
                             percent_down, proof_bytes, settle)

PROOF_FORMAT = "coils-stability-proof-1"
#: Boxes per dimension of the checker's own first cover of the shell.
SHELL_SPLITS = 16
#: At most this many cells in the grid of E's share (a larger proof is refused).
MAX_SHARE_CELLS = 2 ** 20
#: At most this many boxes in the proof's cover of E (the prover writes at most a few thousand).
MAX_COVER_BOXES = 2 ** 20
_NUMBER = r"[0-9][0-9.eE+-]*"
#: The one sentence an asymptotic claim on E alone may state (its numbers are checked).
E_SENTENCE = (rf"every true trajectory starting in the ellipsoid E = \{{\(x - x_e\)\^T P \(x - x_e\) <= (?P<level>{_NUMBER})\}} "
              rf"\(about {_NUMBER}% of X\) stays in it and converges exponentially to the true closed loop's "
              rf"equilibrium x_e \(\|\|x_e\|\| <= (?P<norm>{_NUMBER})\), which is unique in E and locally "
              r"exponentially stable: E lies in its region of attraction")


def _matrix(values, n: int, name: str) -> np.ndarray:
    matrix = np.asarray(values, dtype=np.float64)
    if matrix.shape != (n, n) or not np.all(np.isfinite(matrix)):
        raise Rejected(f"the proof's {name} is not a finite {n} x {n} matrix")
    return matrix


def _norm_upper(lo: np.ndarray, hi: np.ndarray) -> float:
    """An upper bound of ||x|| over the box."""
    far = I(np.maximum(np.abs(lo), np.abs(hi)))
    return float(sqrt(I(far.square()[None].sum(axis=1).hi)).hi[0])


def _krawczyk(model: Model, system, proof: dict) -> tuple[np.ndarray, np.ndarray]:
    """The box X of the proof, where (1) of the module docstring holds."""
    box = proof["krawczyk"]
    lo, hi, m = (np.asarray(box[key], dtype=np.float64) for key in ("lo", "hi", "midpoint"))
    n = len(system.x_lb)
    y = _matrix(box["preconditioner"], n, "preconditioner Y")
    if not (lo.shape == hi.shape == m.shape == (n,) and np.all(lo <= m) and np.all(m <= hi)):
        raise Rejected("the proof's Krawczyk midpoint m does not lie in its box X")
    value = model.closed_loop(system, m[None], m[None])[0]
    jacobian = model.closed_loop(system, lo[None], hi[None])[1][0]
    y_value = matmul(value, y)[0]  # Y F(m)
    y_jacobian = matmul(jacobian.arrange(np.transpose), y).arrange(np.transpose)  # Y J(X)
    image = ((np.eye(n) - y_jacobian) * (I(lo, hi) - m)[None]).sum(axis=1)
    k = (m - y_value) + image
    if not (np.all(k.lo > lo) and np.all(k.hi < hi)):
        raise Rejected("the Krawczyk operator K(X) is not inside the interior of X: no equilibrium is proven")
    return lo, hi


def _lyapunov(proof: dict, n: int) -> tuple[np.ndarray, np.ndarray, float]:
    """P, the shifts s_i and the bound l of (2) of the module docstring, each proven."""
    lyapunov = proof["lyapunov"]
    p = _matrix(lyapunov["matrix"], n, "Lyapunov matrix P")
    shifts, top = np.asarray(lyapunov["shifts"], dtype=np.float64), float(lyapunov["lambda_max"])
    if not np.array_equal(p, p.T):
        raise Rejected("the proof's P is not symmetric")
    if shifts.shape != (n,) or not np.all(shifts > 0) or not top > 0:
        raise Rejected("the proof's shifts s_i and bound l are not positive numbers")
    eye, thin = np.eye(n), I(p)
    tests = [thin, *(thin - shifts[i] * np.outer(eye[i], eye[i]) for i in range(n)), top * eye - thin]
    proven = positive_definite(stack(tests, 0))
    if not proven.all():
        what = "P" if not proven[0] else "l I - P (the bound of lambda_max(P))" if not proven[-1] else \
            "P - s_i e_i e_i^T (the bound of E's extent)"
        raise Rejected(f"not proven positive definite: {what}")
    return p, shifts, top


def _vertices(jacobian: I) -> I:
    """The 2^(n^2) vertex matrices of each interval matrix (B, n, n), as thin intervals."""
    b, n, _ = jacobian.lo.shape
    picks = ((np.arange(2 ** (n * n))[:, None] >> np.arange(n * n)) & 1).astype(bool).reshape(-1, n, n)
    vertices = np.where(picks[None], jacobian.hi[:, None], jacobian.lo[:, None]).reshape(-1, n, n)
    return I(vertices)


def _decrease(model: Model, system, p: np.ndarray, beta: float, lo: np.ndarray, hi: np.ndarray) -> None:
    """(3) of the module docstring on the cover's boxes ``[lo, hi]``."""
    n = p.shape[0]
    try:
        jacobian = model.closed_loop(system, lo, hi)[1]
    except ArithmeticError:
        raise Rejected("the Jacobian's enclosure meets a pole or loses its meaning on E's cover") from None
    a = _vertices(jacobian) if n == 2 else jacobian
    s = matmul(a.arrange(lambda x: np.swapaxes(x, 1, 2).reshape(-1, n)), p).arrange(lambda x: x.reshape(-1, n, n))
    negated = -(s + s.arrange(lambda x: np.swapaxes(x, 1, 2))) - I(p) * (2.0 * beta)  # s = A^T P, P symmetric
    proven = positive_definite(negated)
    if not proven.all():
        k = int(np.argmin(proven)) // (len(proven) // len(lo))
        raise Rejected(f"the decrease of W at rate beta = {printed(beta, 'exact')} is not proven on the cover's box "
                       f"{lo[k].tolist()} - {hi[k].tolist()}")


def _ellipsoid(model: Model, system, proof: dict, box, p, shifts) -> tuple[float, float, np.ndarray, tuple]:
    """rho, beta, the extent bounds sqrt(rho / s_i) of E and a box (lo, hi) holding E for every
    x_e of the Krawczyk box, after (3) of the module docstring."""
    ellipsoid = proof["ellipsoid"]
    rho, beta = float(ellipsoid["level"]), float(ellipsoid["decay_rate"])
    if not (rho > 0 and beta > 0 and np.isfinite(rho)):
        raise Rejected("the proof's level rho and rate beta are not positive numbers")
    extent = sqrt(I(rho) / I(shifts)).hi
    need_lo, need_hi = (I(box[0]) - I(extent)).lo, (I(box[1]) + I(extent)).hi
    lo, hi = (np.asarray(ellipsoid["cover"][key], dtype=np.float64) for key in ("lo", "hi"))
    if lo.ndim != 2 or lo.shape != hi.shape or lo.shape[1] != len(shifts):
        raise Rejected("the proof's cover of E is not a list of boxes")
    if len(lo) > MAX_COVER_BOXES:
        raise Rejected(f"the proof's cover of E has {len(lo)} boxes, more than the {MAX_COVER_BOXES} replayed")
    outer_lo, outer_hi = lo.min(0), hi.max(0)
    why = covers(lo, hi, outer_lo, outer_hi)
    if why or np.any(outer_lo > need_lo) or np.any(outer_hi < need_hi):
        raise Rejected(f"the proof's boxes do not cover E's bounding box ({why or 'E reaches beyond them'})")
    _decrease(model, system, p, beta, lo, hi)
    return rho, beta, extent, (need_lo, need_hi)


def _grid_cells(lo: np.ndarray, hi: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k^n cells (lo, hi rows) of the regular grid of the box [lo, hi], edges shared exactly."""
    edges = [np.linspace(a, b, k + 1) for a, b in zip(lo, hi)]
    index = np.array(np.meshgrid(*[np.arange(k)] * len(lo), indexing="ij")).reshape(len(lo), -1).T
    return (np.stack([e[index[:, d]] for d, e in enumerate(edges)], 1),
            np.stack([e[index[:, d] + 1] for d, e in enumerate(edges)], 1))


def _share(p: np.ndarray, box, rho: float, proof: dict, x_lb: np.ndarray, x_ub: np.ndarray) -> Fraction:
    """(5) of the module docstring: a lower bound of E's share of X, exact."""
    grid = proof["ellipsoid"]["share"]
    lo, hi, k = np.asarray(grid["lo"], np.float64), np.asarray(grid["hi"], np.float64), grid["cells_per_side"]
    n = len(x_lb)
    if (lo.shape != (n,) or hi.shape != (n,) or type(k) is not int or not 1 <= k
            or k ** n > MAX_SHARE_CELLS):
        raise Rejected("the proof's grid of E's share is not a box of at most "
                       f"{MAX_SHARE_CELLS} cells")
    cell_lo, cell_hi = _grid_cells(lo, hi, k)
    if not (np.all(cell_lo < cell_hi) and np.all(np.isfinite(cell_lo)) and np.all(np.isfinite(cell_hi))):
        raise Rejected("the proof's grid of E's share has empty or unbounded cells")
    d_lo, d_hi = (I(cell_lo) - I(box[1])).lo, (I(cell_hi) - I(box[0])).hi  # x - x_e over cell x box
    inside = np.all(cell_lo >= x_lb, axis=1) & np.all(cell_hi <= x_ub, axis=1)
    for corner in range(2 ** n):
        v = I(np.where((corner >> np.arange(n)) & 1, d_hi, d_lo))
        inside &= (v * matmul(v, p)).sum(axis=1).hi <= rho
    if not inside.any():
        return Fraction(0)
    return Fraction(volume(cell_lo[inside], cell_hi[inside]), volume(x_lb[None], x_ub[None]))


def ball_inside(top: float, centre_norm: float, radius: float, rho: float) -> bool:
    """Whether ``l (radius + ||x_e||)^2 <= rho``: then, W being at most ``lambda_max(P) ||x - x_e||^2``,
    the ball ``||x|| <= radius`` lies in E."""
    return bool(radius >= 0 and (I(top) * (I(radius) + centre_norm).square()).hi <= rho)


def _shell(model: Model, system, inner: float, outer: float, result: Replay, progress) -> None:
    """The true Vdot < 0 on a cover of the shell ``inner <= ||x|| <= outer`` (4 of the module
    docstring): a grid of ``[-outer, outer]^n``, its boxes split wherever undecided."""
    n = len(system.x_lb)
    lo, hi = _grid_cells(np.full(n, -outer), np.full(n, outer), SHELL_SPLITS)

    def decided(a: np.ndarray, b: np.ndarray, _) -> np.ndarray:
        vdot = model.true_decrease(system, a, b)[1]
        within = inside_ball(a, b, outer) & ~meets_ball(a, b, inner)
        if np.any(within & (vdot.lo >= 0)):
            k = int(np.argmax(within & (vdot.lo >= 0)))
            raise Rejected(f"refuted on the box {a[k].tolist()} - {b[k].tolist()} of the shell: Vdot >= 0")
        return inside_ball(a, b, inner) | ~meets_ball(a, b, outer) | (vdot.hi < 0)

    settle(lo, hi, decided, result, progress)


def _agree(check: dict, grid: dict, proof: dict, proven: dict) -> None:
    """(6) of the module docstring: the certificate's stability terms against the proof (against
    the grid check's ball where the certificate holds a grid check)."""
    terms = {name: term["value"] for name, term in check["terms"].items()}
    balls = proof["balls"]
    excluded, driven = float(balls["excluded_radius"]), balls["driven_radius"]
    grid_ball = grid["terms"]["excluded_radius"]["value"] if grid else excluded
    share = terms.get("ellipsoid_area_fraction_lower")
    claims = [
        (terms["excluded_radius"] == excluded == grid_ball,
         "the stability check's excluded ball is not the grid check's (or the proof's)"),
        (exact_number(share) is not None and proven["share"] is not None and exact_number(share) <= proven["share"],
         "E's share of X may be below the claimed lower bound (or is not a finite number)"),
        ("driven_radius" not in terms if driven is None else terms.get("driven_radius") == driven <= excluded,
         "the driven radius is not the proof's, or not at most the excluded radius"),
        (terms["ellipsoid_level"] == proven["rho"], "the ellipsoid level is not the proof's"),
        (check["details"]["lyapunov_matrix"] == proof["lyapunov"]["matrix"], "P is not the proof's"),
        (check["details"]["equilibrium_box"] == {key: proof["krawczyk"][key] for key in ("lo", "hi")},
         "the equilibrium box is not the proof's"),
        (terms["decay_rate"] <= proven["beta"], "the decay rate exceeds the proven one"),
        (terms["equilibrium_norm"] >= proven["norm"], "||x_e|| may exceed the claimed bound"),
        (terms["equilibrium_box_width"] == proven["width"], "the equilibrium box's side is not the claimed one"),
        (terms["ellipsoid_extent"] >= proven["extent"], "E's extent may exceed the claimed bound"),
        (terms["ellipsoid_ball_radius"] is None  # no ball claimed (E may not hold the origin)
         or ball_inside(proven["top"], proven["norm"], terms["ellipsoid_ball_radius"], proven["rho"]),
         "the claimed ball around the origin is not proven inside E"),
    ]
    for holds, what in claims:
        if not holds:
            raise Rejected(f"the certificate's stability check disagrees with its proof: {what}")


def _replayed(model: Model, system, proof: dict, result: Replay, progress) -> dict:
    """(1)-(4) of the module docstring; the proven values."""
    if proof.get("format") != PROOF_FORMAT:
        raise Rejected(f"the stability proof is not of the format {PROOF_FORMAT}")
    n = len(system.x_lb)
    box = _krawczyk(model, system, proof)
    p, shifts, top = _lyapunov(proof, n)
    rho, beta, extent, bounding = _ellipsoid(model, system, proof, box, p, shifts)
    norm = _norm_upper(*box)
    excluded, driven = float(proof["balls"]["excluded_radius"]), proof["balls"]["driven_radius"]
    if driven is not None:  # None: E is not linked to the excluded ball
        driven = float(driven)
        if not (driven > 0 and ball_inside(top, norm, driven, rho)):
            raise Rejected(f"the driven ball ||x|| <= {printed(driven, 'exact')} is not proven inside E")
        if driven < excluded:
            _shell(model, system, driven, excluded, result, progress)
    x_lb, x_ub = np.asarray(system.x_lb, np.float64), np.asarray(system.x_ub, np.float64)
    share = _share(p, box, rho, proof, x_lb, x_ub) if "share" in proof["ellipsoid"] else None
    return {"rho": rho, "beta": beta, "top": top, "norm": norm, "extent": float(extent.max()),
            "width": _exact_width(*box), "driven": driven, "excluded": excluded, "share": share,
            "inside_x": bool(np.all(bounding[0] >= x_lb) and np.all(bounding[1] <= x_ub)),
            "ball_inside_x": bool(np.all(x_lb < -excluded) and np.all(x_ub > excluded))}


def _exact_width(lo: np.ndarray, hi: np.ndarray) -> float:
    """The box's largest side, exact: the float differences ``hi - lo`` with their rounding error
    found by TwoSum (Knuth; exact in round-to-nearest) and required to be zero, else the box is
    rejected (a certificate records its side as an exact value)."""
    a, b = np.asarray(hi, dtype=np.float64), -np.asarray(lo, dtype=np.float64)
    s = a + b
    b_virtual = s - a
    error = (a - (s - b_virtual)) + (b - b_virtual)
    if np.any(error != 0) or not np.all(np.isfinite(s)):
        raise Rejected("the equilibrium box's sides are not exact floats, so its recorded side cannot be exact")
    return float(np.max(s))


def _claim_on_e(claim: dict, check: dict, proven: dict) -> None:
    """What an asymptotic claim on E alone states, against the proven values: its statement is
    the check's own sentence of E, with E's proven level and a bound of ||x_e|| at least the
    proven one; its share of X is the check's (the estimate as recorded, the lower bound
    proven); x_e lies in the excluded ball, which lies strictly inside X, and so does E."""
    statement = str(claim.get("statement"))
    matched = re.fullmatch(E_SENTENCE, statement)
    terms = check["terms"]
    claims = [
        (statement == check["details"].get("attraction_claim") and matched is not None
         and float(matched["level"]) == proven["rho"] and float(matched["norm"]) >= proven["norm"],
         "the claim's statement is not the stability check's sentence of the proven E"),
        (claim.get("area_fraction") == terms["ellipsoid_area_fraction"]["value"],
         "the claim's share of X is not the stability check's"),
        (proven["share"] is not None and exact_number(claim.get("area_fraction_lower")) is not None
         and exact_number(claim.get("area_fraction_lower")) <= proven["share"],
         "the claim's lower bound of E's share of X is not proven (or is not a finite number)"),
        (proven["norm"] <= proven["excluded"],
         "x_e is not proven inside the excluded ball, so E attracts to another equilibrium than the origin's"),
        (proven["ball_inside_x"], "the excluded ball is not strictly inside X"),
        (proven["inside_x"], "E is not proven inside X"),
    ]
    for holds, what in claims:
        if not holds:
            raise Rejected(what)


#: What the claim needs of the stability proof: E linked to the passed grid check's ball (an
#: asymptotic claim on the grid's set); E alone (an asymptotic claim on E: no grid check needed,
#: the claim's lower bound of E's share of X proven and ||x_e|| at most the excluded radius); or
#: only the proof itself (a practical claim beside a passed stability check).
NEEDS = ("link", "alone", "proof")


def replay_stability(certificate_path: str | Path, model_path: str | Path, system,
                     progress=lambda boxes: None, needs: str = "link") -> Replay:
    """Replay the stability proof beside ``certificate_path`` (module docstring), and what the
    claim ``needs`` of it (:data:`NEEDS`)."""
    if needs not in NEEDS:
        raise ValueError(f"needs must be one of {NEEDS}")
    alone = needs == "alone"
    result = Replay()
    try:
        certificate, model, _ = load_inputs(Path(certificate_path), Path(model_path), system)
        if system.rhs is None:
            raise Rejected("the stability proof encloses the true closed loop from f's formula, and the system has none")
        proof = json.loads(proof_bytes(certificate, Path(certificate_path), "stability", "proof.json"))
        grid = (certificate.get("checks") or {}).get("grid") or {}
        if grid.get("status") != "pass" and not alone:
            raise Rejected("the certificate holds no passed grid check whose ball the stability check continues")
        proven = _replayed(model, system, proof, result, progress)
        _agree(certificate["checks"]["stability"], grid, proof, proven)
        if proven["driven"] is None and needs == "link":
            raise Rejected("the stability proof does not link E to the grid check's excluded ball")
        if alone:
            _claim_on_e(certificate["claim"], certificate["checks"]["stability"], proven)
    except Rejected as exc:
        result.failures.append(str(exc))
        return result
    except (KeyError, TypeError, ValueError, ArithmeticError) as exc:
        result.failures.append(f"the stability proof or check is malformed or unprovable ({type(exc).__name__}: {exc})")
        return result
    excluded = printed(proven["excluded"], "exact")
    if proven["driven"] is None:
        link = f"is not linked to the excluded ball ||x|| <= {excluded}"
    else:
        driven = printed(proven["driven"], "exact")
        link = f"contains the ball ||x|| <= {driven}" + (
            f", and the true Vdot < 0 on the shell {driven} <= ||x|| <= {excluded}"
            if proven["driven"] < proven["excluded"] else "")
    share = "" if proven["share"] is None else f"(at least {percent_down(proven['share'])} of X) "
    result.claim = (f"the true closed loop has exactly one equilibrium x_e in the Krawczyk box (||x_e|| <= "
                    f"{printed(proven['norm'], 'up')}); E = {{(x - x_e)^T P (x - x_e) <= {printed(proven['rho'], 'exact')}}} "
                    f"{share}is invariant with W(x(t)) <= e^(-k t) W(x(0)), k = {printed(2 * proven['beta'], 'down')}, and "
                    f"{link}")
    return result
