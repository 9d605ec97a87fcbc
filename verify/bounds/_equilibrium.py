"""The true closed loop's equilibrium and its local exponential stability, proven in interval
arithmetic (the ``stability`` check).

Write ``F(x) = f(x, u*(x))`` for the true closed loop and ``J`` for interval enclosures of its
Jacobian over boxes (first-order jets of F; where F has kinks, of its Clarke generalised
Jacobian, for which the mean-value inclusion ``F(y) - F(x) in co J([x, y]) (y - x)`` holds:
Clarke, *Optimization and Nonsmooth Analysis*, Thm. 2.6.5).

**Existence and uniqueness (Krawczyk).** For a box X, a point m of X (here Newton's point, the
box's centre up to the outward rounding of its corners) and a nonsingular float matrix Y, the
Krawczyk operator ``K(X) = m - Y F(m) + (I - Y J(X)) (X - m)`` contains the image of X under
``g(x) = x - Y F(x)``. If ``K(X)`` lies in the interior of X, g maps X into itself, so F has a
zero in X (Brouwer), and it is the only one (every matrix of ``J(X)`` is then nonsingular; Krawczyk
1969, Moore 1977; Neumaier, *Interval Methods for Systems of Equations*, Thm. 5.1.8).

**Local exponential stability (Lyapunov's indirect method, made quantitative).** Take
``W(x) = (x - x_e)^T P (x - x_e)`` with ``P`` positive definite (from the Lyapunov equation of the
midpoint Jacobian, ``A^T P + P A = -I``, or, for a rounder E, from a robust SDP solved by cvxpy;
any P serves, since every inequality below is proven for the P used). If for every box of a cover of the ellipsoid ``E = {W <= rho}`` and every matrix
``A`` of the box's Jacobian enclosure ``P A + A^T P + 2 beta P`` is negative definite, then on E
``Wdot = (x - x_e)^T (P A_x + A_x^T P) (x - x_e) <= -2 beta W`` with ``A_x`` in the convex hull of
those enclosures (mean value along the segment from x_e, which lies in E), the condition being
convex in A. Hence E is invariant, ``W(x(t)) <= e^{-2 beta t} W(x(0))``: x_e is exponentially
stable, E lies in its region of attraction, and x_e is the only equilibrium in E. The negative
definiteness is proven by Rump's test (:mod:`verify.arithmetic._psd`) on each vertex matrix of an
enclosure (two states: the condition is affine in A, so the vertices decide it), or on its
midpoint with the radius as a norm-bounded perturbation.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
import scipy.linalg

from verify.arithmetic._interval import Interval, Jet, round_down, round_up
from verify.arithmetic._partition import grid_boxes, share_lower, volume_lower
from verify.arithmetic._psd import certify_positive_definite
from verify.certificate._numbers import round_significant, round_to_multiple

#: ``closed_loop(lo, hi) -> Jet`` of F over boxes (B, n): values and Jacobians enclosed.
ClosedLoop = Callable[[np.ndarray, np.ndarray], Jet]

#: Newton steps from the origin toward the float equilibrium (an estimate, then proven).
NEWTON_STEPS = 30
#: Half-width of the Krawczyk box, relative to max(1, ||x_e||_inf) (float accuracy of Newton's
#: point is about 1e-16; the box leaves room for the rounding of F and J).
KRAWCZYK_RADIUS = 1e-6
#: Boxes per dimension of the cover of E's bounding box (the Jacobian is enclosed on each), up to
#: four states; beyond, fewer (:func:`cover_splits`), so that the cover holds at most COVER_SPLITS^4
#: boxes (8^6 = 262,144 boxes made a six-state check run for over 20 minutes in 4.5 GB).
COVER_SPLITS = 8
COVER_BOXES = COVER_SPLITS ** 4
#: The decay rate proven on E is this fraction of the rate of the linearisation with the P used.
RATE_FRACTION = 0.1
#: Halvings of the ellipsoid's level in the search for the largest certified one.
LEVEL_STEPS = 24
#: Interval matrices of at most this many entries are tested on their vertex matrices (n <= 2).
MAX_VERTEX_ENTRIES = 4
#: Cover of the robust SDP's box (per dimension), its box in excluded radii, and its decay margin.
ROBUST_SPLITS = 4
ROBUST_REACH = 2.0
ROBUST_MARGIN = 0.05
#: At most this many cells (k per side, k^n of them) of the regular grid over E's bounding box on
#: which E's share of X is bounded below (:func:`ellipsoid_share_lower`).
SHARE_CELLS = 2 ** 16
#: Relative margin kept below 1 in the bounds of E's extent and of P's largest eigenvalue.
DEFINITE_MARGIN = 1e-3


#: Digits kept of a proposal: solvers and LAPACK round differently on other CPUs, and the
#: certificate must not depend on it (any proposal is proven as it is). P, Y and the shifts of
#: the definiteness tests keep 6 significant digits; Newton's point 12 decimals of its scale
#: (:func:`proposed_point`), so that its components at rounding level are 0.
PROPOSAL_DIGITS = {"point": 12, "matrix": 6}

#: Entries of Krawczyk's preconditioner below this share of its largest are set to 0 (:func:`krawczyk`).
SMALL_ENTRY = 1e-6
#: Resolution of the Krawczyk contraction a certificate records (:class:`EquilibriumBox`).
CONTRACTION_STEP = "0.01"


def quantized(values, digits: int, symmetric: bool = True) -> np.ndarray:
    """``values`` rounded to ``digits`` significant digits (a symmetric matrix stays exactly so),
    with -0.0 written as 0.0: the sign of a zero is LAPACK's rounding noise, and it would change
    a proof file's bytes between CPUs."""
    rounded = np.array([round_significant(float(v), digits) for v in np.ravel(values)]).reshape(np.shape(values))
    return (0.5 * (rounded + rounded.T) if symmetric and rounded.ndim == 2 else rounded) + 0.0


def jacobian_at(closed_loop: ClosedLoop, point: np.ndarray) -> np.ndarray:
    """Float midpoint of the Jacobian enclosure at a point (an estimate)."""
    point = np.asarray(point, dtype=np.float64)[None]
    return closed_loop(point, point).grad.mid[0]


def newton_point(closed_loop: ClosedLoop, start: np.ndarray, steps: int = NEWTON_STEPS) -> np.ndarray | None:
    """Newton's iteration on F from ``start`` in float64 (an estimate of the equilibrium; None
    where the Jacobian is singular or the iteration does not settle)."""
    x = np.asarray(start, dtype=np.float64).copy()
    for _ in range(steps):
        point = x[None]
        jet = closed_loop(point, point)
        try:
            step = np.linalg.solve(jet.grad.mid[0], jet.val.mid[0])
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(step)):
            return None
        x = x - step
        if np.max(np.abs(step)) <= 1e-15 * max(1.0, float(np.max(np.abs(x)))):
            break
    return proposed_point(x) if np.all(np.isfinite(x)) else None


def proposed_point(x: np.ndarray) -> np.ndarray:
    """``x`` rounded to :data:`PROPOSAL_DIGITS` ``["point"]`` decimals of its scale, the power of
    ten at or above ``max(1, |x|_inf)``: an absolute grid, so that a component that is 0 up to
    rounding noise (a coordinate of the equilibrium that symmetry keeps at 0) is 0 on every CPU,
    which significant digits would keep as noise, and so is -0.0 (``+ 0.0``). Each step is an
    exactly rounded operation."""
    scale = 10.0 ** max(0, math.ceil(math.log10(max(1.0, float(np.max(np.abs(x)))))))
    return np.round(x / scale, PROPOSAL_DIGITS["point"]) * scale + 0.0


@dataclass(frozen=True)
class EquilibriumBox:
    """The outcome of the Krawczyk test on the box ``[lo, hi]``.

    ``proven``: F has exactly one zero in the box. ``contraction`` bounds from above the largest
    ratio over coordinates of K(X)'s half-width to X's (below 1 where proven), rounded up to a
    multiple of :data:`CONTRACTION_STEP`: its smaller digits are rounding noise of F(m) and Y.
    ``centre`` is the midpoint m and ``preconditioner`` the matrix Y of the test (None where the
    Jacobian's midpoint is singular): the stability proof file records them for coils-check.
    """

    lo: np.ndarray
    hi: np.ndarray
    proven: bool
    contraction: float
    centre: np.ndarray | None = None
    preconditioner: np.ndarray | None = None

    @property
    def width(self) -> float:
        """The box's largest side, exact: the corners lie on a dyadic grid on which float
        subtraction is exact (:func:`dyadic_box`)."""
        return float(np.max(self.hi - self.lo))

    @property
    def norm_upper(self) -> float:
        """Upper bound of ||x|| over the box (so of ||x_e||)."""
        far = np.maximum(np.abs(self.lo), np.abs(self.hi))
        squares = round_up(far * far)  # each at least the exact square; fsum is correctly rounded
        return float(round_up(math.sqrt(float(round_up(math.fsum(squares))))))


def dyadic_box(centre: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The corners of a box holding ``centre +- radius``, on the grid of multiples of
    ``q = 2^(e-52)``, ``2^e`` the power of two above ``max |centre_i| + radius`` (rounded up).

    Each corner is the bound rounded outward (round_down, round_up) and then to the grid (exact:
    q is a power of two), so it is ``k q`` with ``|k| <= 2^52``, and each side ``hi_i - lo_i`` is
    a multiple of q below ``2^53 q``: a float, which the subtraction therefore returns exactly
    (so :attr:`EquilibriumBox.width` is exact). The box grows by at most ``q``, two units in the
    last place of its largest corner, per side.
    """
    m = np.asarray(centre, dtype=np.float64)
    top = float(round_up(np.max(np.abs(m)) + radius))
    q = math.ldexp(1.0, math.frexp(top)[1] - 52)
    return np.floor(round_down(m - radius) / q) * q, np.ceil(round_up(m + radius) / q) * q


def krawczyk(closed_loop: ClosedLoop, centre: np.ndarray, radius: float) -> EquilibriumBox:
    """The Krawczyk test of a box holding ``centre +- radius`` (:func:`dyadic_box`; module docstring)."""
    m = np.asarray(centre, dtype=np.float64)
    lo, hi = dyadic_box(m, radius)
    jacobian = closed_loop(lo[None], hi[None]).grad[0]  # (n, n): J[i, k] = dF_i / dx_k over X
    try:
        inverse = np.linalg.inv(jacobian.mid)
    except np.linalg.LinAlgError:
        return EquilibriumBox(lo, hi, False, math.inf)
    # entries within 1e-6 of the largest carry LAPACK's rounding noise in their leading digits (a
    # structural zero's 1e-17; the trained unicycle's -2.24676e-12 was -2.24678e-12 under other BLAS
    # kernels), so they are set to 0: Y is any matrix, the test proves with the one it is given. On
    # a badly scaled system (states whose scales differ by 1e6) such an entry is needed, and Y as
    # LAPACK gives it is tried next.
    denoised = np.where(np.abs(inverse) < SMALL_ENTRY * np.max(np.abs(inverse)), 0.0, inverse)
    box = _krawczyk_test(closed_loop, m, lo, hi, jacobian, denoised)
    if box.proven or np.array_equal(denoised, inverse):
        return box
    return _krawczyk_test(closed_loop, m, lo, hi, jacobian, inverse)


def _krawczyk_test(closed_loop: ClosedLoop, m: np.ndarray, lo: np.ndarray, hi: np.ndarray, jacobian: Interval,
                   proposal: np.ndarray) -> EquilibriumBox:
    """Whether ``K(X) = m - Y F(m) + (I - Y J(X))(X - m)`` lies in the interior of X = [lo, hi],
    with Y the ``proposal`` quantized (the Y the proof file records)."""
    y = quantized(proposal, PROPOSAL_DIGITS["matrix"], symmetric=False)
    if not np.all(np.isfinite(y)):
        return EquilibriumBox(lo, hi, False, math.inf)
    value = closed_loop(m[None], m[None]).val  # (1, n): F(m) enclosed
    y_value = value.matmul_point(y)[0]  # Y F(m)
    y_jacobian = jacobian.moveaxis(0, 1).matmul_point(y).moveaxis(0, 1)  # (J^T Y^T)^T = Y J
    slope = -y_jacobian + np.eye(len(m))  # I - Y J(X)
    offset = Interval(lo, hi) - m  # X - m, rounded outward
    image = (slope * offset[None, :]).sum(axis=1)
    k = -y_value + m + image
    proven = bool(np.all(k.lo > lo) & np.all(k.hi < hi))
    ratios = round_up(round_up(np.maximum(m - k.lo, k.hi - m)) / round_down(np.maximum(hi - m, m - lo)))
    return EquilibriumBox(lo, hi, proven, round_to_multiple(float(np.max(ratios)), CONTRACTION_STEP, "up"), m, y)


def lyapunov_matrix(jacobian: np.ndarray) -> np.ndarray | None:
    """P solving ``A^T P + P A = -I`` for the float matrix A (scipy), exactly symmetric; None
    where scipy finds no solution."""
    try:
        with warnings.catch_warnings():  # a singular or unstable A: the P found is refused by the proof
            warnings.simplefilter("ignore", RuntimeWarning)
            p = scipy.linalg.solve_continuous_lyapunov(jacobian.T, -np.eye(len(jacobian)))
    except (np.linalg.LinAlgError, ValueError):
        return None
    p = 0.5 * (p + p.T)
    return p if np.all(np.isfinite(p)) else None


def _definite(matrix: np.ndarray, diagonal_error: np.ndarray | None = None) -> bool:
    """Proof that an exactly symmetric float matrix (whose true value differs from it by at most
    ``diagonal_error`` on the diagonal) is positive definite (Rump 2006)."""
    error = None if diagonal_error is None else np.diag(diagonal_error)
    return certify_positive_definite(matrix, error).is_definite


def _shifted(p: np.ndarray, index: int | None, amount: float) -> tuple[np.ndarray, np.ndarray]:
    """``P - amount e_i e_i^T`` (``index`` None: ``amount I - P``) in float and a bound of the
    rounding on its diagonal."""
    n = len(p)
    shift = np.zeros(n)
    if index is None:
        shift[:] = amount
        matrix = shift * np.eye(n) - p
    else:
        shift[index] = amount
        matrix = p - np.diag(shift)
    matrix = 0.5 * (matrix + matrix.T)
    error = round_up(np.abs(np.diag(matrix)) * 2.0**-52)
    error[shift == 0] = 0.0
    return matrix, error


@dataclass(frozen=True)
class QuadraticLyapunov:
    """``W(x) = (x - x_e)^T P (x - x_e)`` with P proven positive definite.

    ``extent_unit[i]`` is an upper bound of ``|x_i - x_e,i|`` on ``{W <= 1}`` (so of
    ``sqrt(rho) extent_unit[i]`` on ``{W <= rho}``); ``lambda_max`` an upper bound of P's largest
    eigenvalue. ``shifts[i]`` is the s_i of the proof ``P - s_i e_i e_i^T`` positive definite
    (so ``W >= s_i (x_i - x_e,i)^2``) behind ``extent_unit[i] >= 1 / sqrt(s_i)``.
    """

    p: np.ndarray
    extent_unit: np.ndarray
    lambda_max: float
    shifts: np.ndarray

    @classmethod
    def prove(cls, p: np.ndarray) -> "QuadraticLyapunov | None":
        """The bounds above, each proven by a definiteness test (None where one fails)."""
        if not _definite(p):
            return None
        n = len(p)
        inverse_diag = quantized(np.diag(np.linalg.inv(p)), PROPOSAL_DIGITS["matrix"])  # LAPACK: a proposal
        extent, shifts = np.empty(n), np.empty(n)
        for i in range(n):  # x^T P x >= s x_i^2 when P - s e_i e_i^T is PSD, so |x_i| <= 1 / sqrt(s)
            s = float(round_down(1.0 / (inverse_diag[i] * (1.0 + DEFINITE_MARGIN))))
            matrix, error = _shifted(p, i, s)
            if not (s > 0 and _definite(matrix, error)):
                return None
            extent[i] = float(round_up(math.sqrt(float(round_up(1.0 / s)))) * (1 + 4e-16))
            shifts[i] = s
        top = float(round_up(quantized(np.linalg.eigvalsh(p).max(), PROPOSAL_DIGITS["matrix"]) * (1.0 + DEFINITE_MARGIN)))
        matrix, error = _shifted(p, None, top)
        if not _definite(matrix, error):
            return None
        return cls(p, extent, top, shifts)

    def ball_radius(self, rho: float, centre_norm: float) -> float:
        """A radius R (rounded down) with the ball ||x|| <= R inside ``{W <= rho}``: for x in the
        ball, ``W <= lambda_max (R + ||x_e||)^2``."""
        radius = float(round_down(round_down(math.sqrt(float(round_down(rho / self.lambda_max)))) - centre_norm))
        radius *= 1.0 - 1e-12
        # check the inequality it rests on in outward-rounded arithmetic
        reach = round_up(radius + centre_norm)
        return radius if radius > 0 and float(round_up(self.lambda_max * round_up(reach * reach))) <= rho else 0.0


def _vertex_matrices(jacobian: Interval) -> Interval:
    """The interval matrices (B, n, n) as their 2^(n^2) vertex matrices each (thin intervals),
    where ``n^2 <= MAX_VERTEX_ENTRIES``; else unchanged. The condition tested on them is affine
    in A, so it holds on an interval matrix exactly when it holds on its vertices."""
    b, n, _ = jacobian.shape
    if n * n > MAX_VERTEX_ENTRIES:
        return jacobian
    picks = (np.arange(2 ** (n * n))[:, None] >> np.arange(n * n)) & 1  # (V, n^2)
    picks = picks.reshape(-1, 1, n, n).astype(bool)
    vertices = np.where(picks, jacobian.hi[None], jacobian.lo[None]).reshape(-1, n, n)
    return Interval(vertices)


def cover_splits(n: int) -> int:
    """Boxes per dimension of E's cover in n dimensions: :data:`COVER_SPLITS`, or the largest k with
    k^n <= :data:`COVER_BOXES`."""
    k = COVER_SPLITS
    while k > 1 and k ** n > COVER_BOXES:
        k -= 1
    return k


def ellipsoid_cover(lyapunov: QuadraticLyapunov, box: EquilibriumBox, rho: float,
                    splits: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The ``splits^n`` boxes (lo, hi) covering the bounding box of ``{W <= rho}`` for every x_e in
    the Krawczyk box (``splits`` by default :func:`cover_splits`): the cover on which
    :func:`decrease_proven` encloses the Jacobian."""
    return grid_boxes(*bounding_box(lyapunov, box, rho), splits or cover_splits(len(box.lo)))


def bounding_box(lyapunov: QuadraticLyapunov, box: EquilibriumBox, rho: float) -> tuple[np.ndarray, np.ndarray]:
    """A box (lo, hi) holding ``{W <= rho}`` for every x_e in the Krawczyk box (E's extent around it)."""
    half = round_up(math.sqrt(rho) * lyapunov.extent_unit * (1 + 4e-16))
    return round_down(box.lo - half), round_up(box.hi + half)


def decrease_proven(closed_loop: ClosedLoop, lyapunov: QuadraticLyapunov, box: EquilibriumBox, rho: float,
                    beta: float, splits: int | None = None) -> bool:
    """Whether ``P A + A^T P + 2 beta P`` is proven negative definite for every A in the Jacobian
    enclosure of every box of a ``splits^n`` cover of ``{W <= rho}``'s bounding box (module
    docstring): on each vertex matrix of the enclosures (small n), or on the enclosure with its
    radius as a norm-bounded perturbation (Rump's test with an error bound)."""
    lo, hi = ellipsoid_cover(lyapunov, box, rho, splits)
    try:
        jacobian = _vertex_matrices(closed_loop(lo, hi).grad)  # (B', n, n)
    except (ArithmeticError, ValueError):  # an enclosure meets a pole of f: nothing proven there
        return False
    p = lyapunov.p
    # J^T P per matrix: (B', k, i) x P[i, j]; M = -(J^T P + P J) - 2 beta P must be positive definite
    jt_p = jacobian.moveaxis(1, 2).matmul_point(p.T)
    negated = -(jt_p + jt_p.moveaxis(1, 2)) - (Interval(p) * (2.0 * beta))[None]
    for lo_b, hi_b in zip(negated.lo, negated.hi):
        centre = 0.5 * (0.5 * (lo_b + hi_b) + 0.5 * (lo_b + hi_b).T)
        if not np.all(np.isfinite(centre)):
            return False
        error = np.maximum(round_up(hi_b - centre), round_up(centre - lo_b))
        if not certify_positive_definite(centre, error).is_definite:
            return False
    return True


def robust_lyapunov_matrix(closed_loop: ClosedLoop, box: EquilibriumBox, half_width: float,
                           splits: int = ROBUST_SPLITS) -> np.ndarray | None:
    """A proposal of P for a rounder E (a solver's output, proven afterwards like any P): the
    SDP ``min kappa`` s.t. ``I <= P <= kappa I`` and ``P A + A^T P <= -ROBUST_MARGIN P`` for the
    vertex matrices (small n; else the midpoints) of the Jacobian enclosures on a ``splits^n``
    cover of ``x_e +- half_width`` (cvxpy with Clarabel; None where it finds no solution)."""
    import cvxpy as cp

    lo, hi = grid_boxes(round_down(box.lo - half_width), round_up(box.hi + half_width), splits)
    try:
        jacobian = closed_loop(lo, hi).grad
    except (ArithmeticError, ValueError):
        return None
    matrices = _vertex_matrices(jacobian).mid
    n = len(box.lo)
    p, kappa = cp.Variable((n, n), symmetric=True), cp.Variable()
    constraints = [p >> np.eye(n), p << kappa * np.eye(n)]
    constraints += [p @ a + a.T @ p << -ROBUST_MARGIN * p for a in matrices]
    problem = cp.Problem(cp.Minimize(kappa), constraints)
    try:
        problem.solve(solver=cp.CLARABEL)
    except cp.error.SolverError:
        return None
    if problem.status != cp.OPTIMAL or p.value is None:
        return None
    found = 0.5 * (p.value + p.value.T)
    return found if np.all(np.isfinite(found)) else None


@dataclass(frozen=True)
class CertifiedEllipsoid:
    """``E = {W <= rho}`` on which ``Wdot <= -2 beta W`` is proven (only built when proven);
    ``ball_radius`` is a radius of a ball around the origin proven inside E; ``method`` says
    where P came from."""

    lyapunov: QuadraticLyapunov
    rho: float
    beta: float
    ball_radius: float
    method: str = ""

    @property
    def extent(self) -> np.ndarray:
        """Upper bounds of ``|x_i - x_e,i|`` on E."""
        return np.asarray(round_up(math.sqrt(self.rho) * self.lyapunov.extent_unit * (1 + 4e-16)))


def largest_ellipsoid(closed_loop: ClosedLoop, lyapunov: QuadraticLyapunov, box: EquilibriumBox,
                      x_lb: np.ndarray, x_ub: np.ndarray, steps: int = LEVEL_STEPS) -> CertifiedEllipsoid | None:
    """The largest level rho found (from the largest E whose bounding box lies in X, quartering,
    then bisecting in log scale) at which :func:`decrease_proven` holds with
    ``beta = RATE_FRACTION / (2 lambda_max(P))``."""
    beta = RATE_FRACTION / (2.0 * lyapunov.lambda_max)
    room = np.minimum(round_down(box.lo - np.asarray(x_lb, float)), round_down(np.asarray(x_ub, float) - box.hi))
    if not np.all(room > 0):
        return None
    proven, rejected = None, None
    rho = float(np.min(room / lyapunov.extent_unit)) ** 2 * (1.0 - 1e-6)
    for _ in range(steps):
        if decrease_proven(closed_loop, lyapunov, box, rho, beta):
            proven = rho
            if rejected is None:
                break
        else:
            rejected = rho
        rho = math.sqrt(proven * rejected) if proven is not None else rho / 4.0
        if proven is not None and rejected / proven < 1.05:
            break
    if proven is None:
        return None
    return CertifiedEllipsoid(lyapunov, proven, beta, lyapunov.ball_radius(proven, box.norm_upper))


def share_cells_per_side(n: int) -> int:
    """Cells per side of the grid of :func:`ellipsoid_share_lower` in n dimensions: the largest k
    with k^n <= SHARE_CELLS (1 from n = 17 on: the one cell, E's bounding box, is never inside E)."""
    k = max(1, round(SHARE_CELLS ** (1.0 / n)))
    while k ** n > SHARE_CELLS:  # the float root may round up
        k -= 1
    return k


def boxes_inside_ellipsoid(p: np.ndarray, box: EquilibriumBox, rho: float, lo: np.ndarray,
                           hi: np.ndarray) -> np.ndarray:
    """Whether each box ``[lo, hi]`` (B, n) lies in ``{(x - x_e)^T P (x - x_e) <= rho}`` for every
    x_e of the Krawczyk box, proven in outward-rounded interval arithmetic: with ``d = x - x_e``
    in the box ``D = [lo, hi] - [box.lo, box.hi]``, centre c and radius r (``d = c + h``,
    ``|h| <= r``), ``d^T P d = c^T P c + (P c + P^T c)^T h + h^T P h`` is enclosed term by term
    (the centred form: its overestimate shrinks with r)."""
    d = Interval(lo, hi) - Interval(box.lo, box.hi)
    c, r = d.mid_rad()
    centre, h = Interval(c), Interval(-r, r)
    pc = centre.matmul_point(p)  # rows c @ P^T = (P c)^T
    w = ((centre * pc).sum(-1) + ((pc + centre.matmul_point(p.T)) * h).sum(-1)
         + (h.matmul_point(p) * h).sum(-1))
    return w.hi <= rho


def ellipsoid_share_lower(ellipsoid: CertifiedEllipsoid, box: EquilibriumBox, x_lb: np.ndarray,
                          x_ub: np.ndarray) -> float:
    """A lower bound of the share of X = [x_lb, x_ub] inside E (for every x_e of the Krawczyk
    box): the volume of the cells of a k^n grid (:func:`share_cells_per_side`) over E's bounding
    box (:func:`bounding_box`) that lie in X and, proven by :func:`boxes_inside_ellipsoid`, in E
    (:func:`volume_lower`), over X's volume, rounded down."""
    x_lb, x_ub = np.asarray(x_lb, float), np.asarray(x_ub, float)
    lo, hi = grid_boxes(*bounding_box(ellipsoid.lyapunov, box, ellipsoid.rho), share_cells_per_side(len(x_lb)))
    inside = (boxes_inside_ellipsoid(ellipsoid.lyapunov.p, box, ellipsoid.rho, lo, hi)
              & np.all(lo >= x_lb, axis=1) & np.all(hi <= x_ub, axis=1))
    return share_lower(volume_lower(lo[inside], hi[inside]), x_lb, x_ub)


LYAPUNOV_METHOD = "P from A^T P + P A = -I at the Jacobian's midpoint (scipy)"
ROBUST_METHOD = (f"P from an SDP over the Jacobian enclosures of x_e +- {ROBUST_REACH:g} x the excluded radius "
                 "(cvxpy, Clarabel; a proposal, proven like any P)")


def stable_ellipsoid(closed_loop: ClosedLoop, box: EquilibriumBox, x_lb: np.ndarray, x_ub: np.ndarray,
                     wanted_radius: float) -> CertifiedEllipsoid | None:
    """The certified ellipsoid whose ball around the origin is largest, from P of the Lyapunov
    equation at the equilibrium, then (where that ball is smaller than ``wanted_radius``) from the
    robust SDP; None where neither P gives one."""
    proposals = ((LYAPUNOV_METHOD, lambda: lyapunov_matrix(jacobian_at(closed_loop, 0.5 * (box.lo + box.hi)))),
                 (ROBUST_METHOD, lambda: robust_lyapunov_matrix(closed_loop, box, ROBUST_REACH * wanted_radius)))
    best = None
    for method, propose in proposals:
        p = propose()
        p = None if p is None else quantized(p, PROPOSAL_DIGITS["matrix"])
        lyapunov = QuadraticLyapunov.prove(p) if p is not None else None
        found = largest_ellipsoid(closed_loop, lyapunov, box, x_lb, x_ub) if lyapunov is not None else None
        if found is not None and (best is None or found.ball_radius > best.ball_radius):
            best = replace(found, method=method)
        if best is not None and best.ball_radius >= wanted_radius:
            break
    return best
