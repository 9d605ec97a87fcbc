"""Upper bounds of the true Vdot over boxes from samples of f: the bound of the ``local_data`` check.

For x in a cell C and a sample (y_i, v_i) with measured xdot_i = f(y_i, v_i) (up to the label's
error m_i: its mismatch with f's formula, or the stated label noise), two bounds hold; the check
takes, per cell, the least over its k nearest samples and both bounds.

**Lipschitz bound** (any system; L_f stated by the user or derived from f's formula). With
z = (x, u*(x)) and z_i = (y_i, v_i),

    Vdot(x) = gradV(x)^T xdot_i + gradV(x)^T (f(z) - f(z_i)) + gradV(x)^T (f(z_i) - xdot_i)
            <= max_C gradV^T xdot_i + max_C ||gradV|| (L_f(H_i) max_z ||z - z_i|| + m_i),

L_f(H_i) a bound of the Jacobian of f on the hull H_i of the graph box C x u*(C) and z_i: the
interval Jacobian of f's formula there where it has one, else the global L_f.

**Closed-loop Jacobian bound** (f's formula known). With F(x) = f(x, u*(x)) the true closed loop,
F(y_i) = xdot_i + (f(y_i, u*(y_i)) - f(y_i, v_i)) + (f(y_i, v_i) - xdot_i), and by the mean-value
theorem (Clarke's, for the non-smooth u*) F(x) - F(y_i) lies in J_F(H_i) (x - y_i), J_F(H_i) the
interval Jacobian of F on the hull H_i of C and y_i. Hence

    Vdot(x) <= max_C gradV^T xdot_i + max [gradV(C)^T J_F(H_i) (C - y_i)]
               + max_C ||gradV|| (L_u(y_i) ||u*(y_i) - v_i|| + m_i),

L_u(y_i) a bound of f's Jacobian on the segment from (y_i, v_i) to (y_i, u*(y_i)). This keeps
the directions: where the controller stabilises, gradV^T J_F is far smaller than ||gradV|| L_f
(measured on the bundled pendulum: 4.1 against 60 at the median), and samples on the closed
loop (v_i = u*(y_i)) lose nothing to the input.

The model f* enters neither bound: by the triangle inequality the Lipschitz bound is never above
the one of Theorem 2's proof with the same sample, which pays for the model error
||xdot_i - f*(z_i)|| and for L_f* besides L_f.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from coils.systems import System
from verify.arithmetic._extract import ModelSpec
from verify.arithmetic._interval import Interval, round_down, round_up
from verify.bounds import _enclosures as enc
from verify.bounds._lipschitz import true_lipschitz_on_boxes
from verify.bounds._cells import PROOF_BOUND_BITS
from verify.certificate._numbers import rounded_outward


def _norm_bound(parts) -> np.ndarray:
    """Upper bound of the Euclidean norm of a vector of intervals (B, 1) each."""
    return round_up(np.sqrt(sum(np.maximum(np.abs(p.lo), np.abs(p.hi))[:, 0] ** 2 for p in parts)))


def _farthest(lo: np.ndarray, hi: np.ndarray, samples: np.ndarray) -> np.ndarray:
    """Upper bound of the distance from any point of each box (B, d) to each of its samples (B, k, d)."""
    gap = np.maximum(np.abs(lo[:, None, :] - samples), np.abs(hi[:, None, :] - samples))
    return round_up(np.sqrt((gap ** 2).sum(-1)))


class OffLoopBounds:
    """Upper bounds of ``||f(y_i, u*(y_i)) - f(y_i, v_i)||`` per sample: the interval Jacobian of
    f's formula on the segment box times an upper bound of ``||u*(y_i) - v_i||`` (u* enclosed in
    interval arithmetic at y_i), computed on first use (the cells query a fraction of the data)."""

    def __init__(self, spec: ModelSpec, system: System, points: np.ndarray, lf: float) -> None:
        self._spec, self._points, self._lf = spec, points, lf
        self._n = system.state_dim
        self._local_lf = true_lipschitz_on_boxes(system)
        self._bounds = np.zeros(len(points))
        self._known = np.zeros(len(points), dtype=bool)

    def __getitem__(self, index: np.ndarray) -> np.ndarray:
        missing = np.unique(index[~self._known[index]])
        if missing.size:
            y, v = self._points[missing, :self._n], self._points[missing, self._n:]
            u_lo, u_hi = enc.controller_bounds(self._spec, y)
            gap = round_up(np.sqrt((np.maximum(np.abs(u_lo - v), np.abs(u_hi - v)) ** 2).sum(1)))
            slope = np.minimum(self._lf, self._local_lf(np.hstack([y, np.minimum(u_lo, v)]),
                                                        np.hstack([y, np.maximum(u_hi, v)])))
            self._bounds[missing] = round_up(slope * gap)
            self._known[missing] = True
        return self._bounds[index]


class DataDecreaseBound:
    """``(lo, hi) -> (V, upper bound of the true Vdot, upper bound at the centre)`` over boxes,
    from the samples ``points`` = (y_i, v_i) with labels ``xdot`` (module docstring): the least
    of the bounds over the ``k`` samples nearest each box's graph point (centre, u*(centre)).

    The third value is the same bound at the box's centre point where no sample lies within
    the box's half-diagonal of it (else -inf): where it is >= 0 these data cannot prove decrease
    there at any cell size, and a smaller box would hold no sample either; the box needs data,
    not splitting.
    """

    def __init__(self, spec: ModelSpec, system: System, points: np.ndarray, xdot: np.ndarray, lf: float,
                 k: int, mismatch=0.0) -> None:
        self.spec, self.system, self.points, self.xdot, self.k = spec, system, points, xdot, k
        self.lf = float(round_up(lf))
        self.mismatch = np.broadcast_to(np.asarray(mismatch, dtype=np.float64), (len(points),))  # per sample
        self.tree = cKDTree(points)
        self.local_lf = true_lipschitz_on_boxes(system)
        self.off_loop = OffLoopBounds(spec, system, points, self.lf) if system.rhs is not None else None
        self._chosen: dict[bytes, int] = {}  # a box's corners -> the sample of its least bound

    @property
    def basis(self) -> str:
        """What the bound rests on besides the data, in words."""
        if self.off_loop is not None:
            return "the data and the interval Jacobian of f's formula (never f's values)"
        if self.local_lf is not None:
            return "the data and the stated Lipschitz bounds of f (global and per box) alone"
        return "the data and the stated L_f alone"

    def _lipschitz(self, grad, u: Interval, x_lo, x_hi, index) -> np.ndarray:
        """max ||gradV|| (L_f(H_j) max ||z - z_j|| + m_j) per box and sample (B, k)."""
        z_lo, z_hi = np.hstack([x_lo, u.lo]), np.hstack([x_hi, u.hi])
        samples = self.points[index]
        true_lf = self.lf
        if self.local_lf is not None:
            hull_lo = np.minimum(z_lo[:, None, :], samples).reshape(-1, samples.shape[-1])
            hull_hi = np.maximum(z_hi[:, None, :], samples).reshape(-1, samples.shape[-1])
            true_lf = np.minimum(self.lf, self.local_lf(hull_lo, hull_hi)).reshape(index.shape)
        reach = round_up(round_up(true_lf * _farthest(z_lo, z_hi, samples)) + self.mismatch[index])
        return round_up(_norm_bound(grad)[:, None] * reach)

    def _closed_loop(self, grad, x_lo, x_hi, index) -> np.ndarray:
        """max gradV(C)^T J_F(H_j) (C - y_j) + max ||gradV|| (off-loop_j + m_j) per box and sample (B, k)."""
        n = self.system.state_dim
        y = self.points[index][..., :n]                                        # (B, k, n)
        hull_lo = np.minimum(x_lo[:, None, :], y).reshape(-1, n)
        hull_hi = np.maximum(x_hi[:, None, :], y).reshape(-1, n)
        xh = enc.variables(hull_lo, hull_hi, 1, centred=False)
        jacobian = enc.true_dynamics(self.system, xh, enc.controller(self.spec, xh)).grad  # (B k, n, n)
        jacobian = Interval(jacobian.lo.reshape(*index.shape, n, n), jacobian.hi.reshape(*index.shape, n, n))
        step = Interval(round_down(x_lo[:, None, :] - y), round_up(x_hi[:, None, :] - y))  # x - y_j
        moved = (jacobian * Interval(step.lo[..., None, :], step.hi[..., None, :])).sum(-1)  # (B, k, n)
        g = Interval.concatenate(list(grad), axis=1)                            # (B, n)
        along = (Interval(g.lo[:, None, :], g.hi[:, None, :]) * moved).sum(-1)  # (B, k)
        rest = round_up(round_up(self.off_loop[index]) + self.mismatch[index])
        return round_up(along.hi + round_up(_norm_bound(grad)[:, None] * rest))

    def _bounds(self, along, grad, u: Interval, x_lo, x_hi, index) -> np.ndarray:
        """The bound (module docstring) per box and sample (B, k)."""
        value = np.stack([a.hi[:, 0] for a in along], 1)                        # max gradV^T xdot_j
        if self.off_loop is None:
            spread = self._lipschitz(grad, u, x_lo, x_hi, index)
        else:
            spread = self._closed_loop(grad, x_lo, x_hi, index)
        return round_up(value + spread)

    def _evaluate(self, lo: np.ndarray, hi: np.ndarray):
        """V over the boxes (B, 1), the bound over each box and at its centre per sample (B, k),
        the samples' indices and the distance to the nearest (B, k), (B,)."""
        n = self.spec.state_dim
        x2 = enc.variables(lo, hi, 2)
        v2 = enc.lyapunov(self.spec, x2)
        grad = enc.components(enc.gradient(v2, n))
        u = enc.controller(self.spec, enc.first_order(x2))
        centre = 0.5 * (lo + hi)
        distance, index = self.tree.query(np.hstack([centre, u.centre.val.mid]), k=self.k)
        distance, index = distance.reshape(len(lo), -1), index.reshape(len(lo), -1)
        rates = self.xdot[index]                                                # (B, k, n)
        along = []                                                              # gradV^T xdot_j, mean-value refined
        for j in range(index.shape[1]):
            term = grad[0] * rates[:, j, :1]
            for i in range(1, n):
                term = term + grad[i] * rates[:, j, i:i + 1]
            along.append(term)
        box = self._bounds([a.val for a in along], [g.val for g in grad], u.val, lo, hi, index)
        at_centre = self._bounds([a.centre.val for a in along], [g.centre.val for g in grad], u.centre.val,
                                 centre, centre, index)
        return v2.val, box, at_centre, index, distance[:, 0]

    def __call__(self, lo: np.ndarray, hi: np.ndarray):
        value, box, at_centre, index, nearest = self._evaluate(lo, hi)
        self._chosen.update(zip(map(bytes, np.hstack([lo, hi])), _least(box, index)))
        box, at_centre = box.min(1), at_centre.min(1)
        no_sample_inside = nearest > 0.5 * np.sqrt(((hi - lo) ** 2).sum(1))
        at_centre = np.where(no_sample_inside, at_centre, -np.inf)
        return value, Interval(np.full_like(box, -np.inf), box)[:, None], Interval(at_centre)[:, None]

    def proving_samples(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Per box, the index (into ``points``) of the sample whose bound is the least over the
        box (:func:`_least`), as chosen when the box was evaluated (else evaluated now)."""
        keys = list(map(bytes, np.hstack([lo, hi])))
        missing = [k for k, key in enumerate(keys) if key not in self._chosen]
        if missing:
            self(lo[missing], hi[missing])
        return np.array([self._chosen[key] for key in keys], dtype=np.int64)


def _least(bounds: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Per box, the sample of the least bound (B, k) -> (B,), chosen so that every CPU chooses
    the same one: the least bound rounded up to :data:`verify.bounds._cells.PROOF_BOUND_BITS`
    significant bits (a bound's last bits differ between CPUs), ties broken by the lower index.
    Its own bound is at most that rounded value, so where the box's bound is negative (and not
    subnormal, which rounds to -0), the chosen sample's is too."""
    key = rounded_outward(bounds, PROOF_BOUND_BITS, up=True)
    best = np.lexsort((index, key), axis=1)[:, 0]
    return index[np.arange(len(index)), best]
