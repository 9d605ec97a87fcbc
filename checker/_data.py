"""Replay a certificate's local-data proof without trusting the prover.

A passed ``local_data`` check claims what a grid proof claims (:mod:`checker._replay`, (1)-(5)),
with the true Vdot of (4) bounded from the data instead of f's values: if its stated assumptions
hold, every true trajectory starting in the origin's component of {V <= c} stays in it and
reaches the excluded ball. The proof file ``NAME.local_data.proof.npy`` lists the cells and, in
its last column, for every cell where decrease is needed, the dataset row i of one sample
(y_i, v_i, xdot_i) (-1 for none). The checker tests the data to be the certificate's (its
SHA-256 digest), the stated bounds to be the certificate's, the sample to lie in X x U, and then
proves Vdot < 0 on the cell C (split in 2^n where too wide, each part keeping the sample) from
that sample alone, in its own arithmetic:

* **f without a formula** (the stated L_f, per-box ``local_lipschitz`` and ``label_noise`` m_i:
  assumptions). With z = (x, u*(x)) and z_i = (y_i, v_i),
  ``Vdot(x) <= max_C gradV . xdot_i + max_C ||gradV|| (L ||z - z_i|| + m_i)``, L the least of
  the stated L_f and ``local_lipschitz`` on the hull of C x u*(C) and z_i.
* **f with a formula**: with F(x) = f(x, u*(x)) the true closed loop and J_F(H) the checker's
  enclosure of its Jacobian on the hull H of C and y_i (the mean-value theorem),
  ``Vdot(x) = gradV . xdot_i + gradV . (F(x) - F(y_i)) + gradV . (F(y_i) - xdot_i)
  <= max_C gradV . xdot_i + max [gradV(C) . J_F(H) (C - y_i)] + max_C ||gradV|| ||F(y_i) - xdot_i||``,
  F(y_i) enclosed from the formula: nothing is assumed, and the labels need not be exact.

Nothing the prover computed is used as a bound: a sample the proof names either proves its cell
in this arithmetic or the proof is rejected.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from checker._arith import I, sqrt
from checker._model import Model
from checker._replay import (Rejected, Replay, load_inputs, region_claim, region_decided, region_proof, settle,
                             share_replayed)
from coils.data import Dataset, load_dataset, recorded_dataset, stated_label_noise
from coils.errors import InputError
from coils.systems import in_xu, xu_box

CHECK = "local_data"
PASSED = ("pass", "pass_under_assumptions")


def _norm_upper(parts: I) -> np.ndarray:
    """Upper bounds of the Euclidean norms of interval rows (B, d)."""
    return sqrt(I(parts.square().sum(axis=1).hi)).hi


def _farthest(lo: np.ndarray, hi: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Upper bounds of ``max ||z - p||`` over each box [lo, hi] (B, d) to its point p (B, d)."""
    below, above = I(lo) - I(points), I(hi) - I(points)
    reach = np.maximum(np.maximum(np.abs(below.lo), np.abs(below.hi)), np.maximum(np.abs(above.lo), np.abs(above.hi)))
    return _norm_upper(I(reach))


class DataBound:
    """``(grad, lo, hi, rows) -> upper bounds of the true Vdot`` over boxes (B,), ``grad`` the
    enclosure of gradV over them, each from the sample of its dataset row (module docstring;
    +inf where the row is -1)."""

    def __init__(self, model: Model, system, data: Dataset) -> None:
        self.model, self.system, self.data = model, system, data
        self.n = len(system.x_lb)
        self.noise = np.zeros(len(data))  # the stated label noise, asked at the samples inside X x U (as the prover)
        inside = in_xu(system, data.x, data.u)
        noise = stated_label_noise(system, data.x[inside], data.u[inside]) if system.rhs is None else None
        if noise is not None:
            self.noise[inside] = noise
        if system.rhs is None and system.lipschitz_bound is None:
            raise Rejected("the system has neither a formula of f nor a stated L_f: no local-data bound holds")

    def __call__(self, grad: I, lo: np.ndarray, hi: np.ndarray, rows: np.ndarray) -> np.ndarray:
        bound = np.full(len(lo), np.inf)
        used = rows >= 0
        if used.any():
            bound[used] = self._bound(grad[used], lo[used], hi[used], rows[used])
        return bound

    def _bound(self, grad: I, lo, hi, rows) -> np.ndarray:
        rates = self.data.xdot[rows]
        along = (grad * I(rates)).sum(axis=1)                                   # gradV . xdot_i
        if self.system.rhs is None:
            spread = I(_norm_upper(grad)) * self._reach(lo, hi, rows)
        else:
            spread = self._closed_loop(grad, lo, hi, rows)
        return (I(along.hi) + spread).hi

    def _reach(self, lo, hi, rows) -> I:
        """``L max ||z - z_i|| + m_i`` over the graph box C x u*(C) (f without a formula)."""
        u = self.model.controller(I(lo, hi))
        z_lo, z_hi = np.hstack([lo, u.lo]), np.hstack([hi, u.hi])
        sample = np.hstack([self.data.x[rows], self.data.u[rows]])
        slope = np.full(len(lo), float(np.nextafter(float(self.system.lipschitz_bound), np.inf)))
        if self.system.local_lipschitz is not None:  # on the hull within X x U, where the segments lie
            box_lo, box_hi = xu_box(self.system)
            hull_lo = np.clip(np.minimum(z_lo, sample), box_lo, box_hi)
            hull_hi = np.clip(np.maximum(z_hi, sample), box_lo, box_hi)
            local = np.asarray(self.system.local_lipschitz(hull_lo, hull_hi), dtype=np.float64).reshape(-1)
            if local.shape != slope.shape or not np.all(np.isfinite(local) & (local >= 0)):
                raise InputError("the system's local_lipschitz(lo, hi) must return one finite bound >= 0 per box")
            slope = np.minimum(slope, local)
        return I(slope) * I(_farthest(z_lo, z_hi, sample)) + I(self.noise[rows])

    def _closed_loop(self, grad: I, lo, hi, rows) -> I:
        """``max gradV(C) . J_F(H) (C - y_i) + max ||gradV|| ||F(y_i) - xdot_i||`` (f's formula)."""
        y = self.data.x[rows]
        _, jacobian = self.model.closed_loop(self.system, np.minimum(lo, y), np.maximum(hi, y))   # (B, n, n)
        step = I((I(lo) - I(y)).lo, (I(hi) - I(y)).hi)                                             # x - y_i
        moved = (jacobian * I(step.lo[:, None, :], step.hi[:, None, :])).sum(axis=2)             # (B, n)
        at_sample, _ = self.model.closed_loop(self.system, y, y)                                   # F(y_i)
        residual = _norm_upper(at_sample - I(self.data.xdot[rows]))
        return I((grad * moved).sum(axis=1).hi) + I(_norm_upper(grad)) * I(residual)


def _dataset(certificate: dict, payload: dict, model_path: Path, system, data_path) -> Dataset:
    """The data of the proof: ``data_path`` if given, else the dataset the model file records;
    either way the certificate's (SHA-256 digest)."""
    try:
        data = load_dataset(data_path, system) if data_path is not None else \
            recorded_dataset(dict(payload.get("dataset") or {}), system, model_path.resolve().parent)[0]
    except InputError as exc:
        raise Rejected(f"the data of the local-data proof cannot be read: {exc}") from None
    if data.digest != (certificate.get("dataset") or {}).get("digest"):
        raise Rejected("the data are not the certificate's (SHA-256 digest differs)")
    return data


def _samples(rows: np.ndarray, n: int, data: Dataset, system) -> np.ndarray:
    """The proof's sample column as dataset rows, every one a row of the data inside X x U."""
    if rows.shape[1] != 2 * n + 5:
        raise Rejected(f"the local-data proof file does not hold {2 * n + 5} columns per cell")
    column = rows[:, -1]
    if not np.all((column == np.round(column)) & (column >= -1) & (column < len(data))):
        raise Rejected("the local-data proof names a sample that is not a row of the data")
    samples = column.astype(np.int64)
    used = samples[samples >= 0]
    inside = in_xu(system, data.x[used], data.u[used])
    if not inside.all():
        raise Rejected(f"the local-data proof uses the sample of row {int(used[~inside][0])}, outside X x U")
    return samples


def replay_local_data(certificate_path: str | Path, model_path: str | Path, system, data_path=None,
                      progress=lambda boxes: None) -> Replay:
    """Replay the local-data proof beside ``certificate_path`` (module docstring), from the data
    ``data_path`` (default: the dataset the model file records)."""
    result = Replay()
    certificate_path, model_path = Path(certificate_path), Path(model_path)
    try:
        certificate, model, payload = load_inputs(certificate_path, model_path, system)
        lo, hi, rows, level, radius = region_proof(certificate, certificate_path, CHECK, system, PASSED)
        data = _dataset(certificate, payload, model_path, system, data_path)
        samples = _samples(rows, len(system.x_lb), data, system)
        bound = DataBound(model, system, data)
        x_lb, x_ub = np.asarray(system.x_lb, dtype=np.float64), np.asarray(system.x_ub, dtype=np.float64)
        result.cells = len(lo)

        def decided(a, b, tags):
            value, grad = model.lyapunov(a, b)
            return region_decided(value, np.full(len(a), -np.inf), bound(grad, a, b, tags), a, b, level, radius,
                                  x_lb, x_ub)

        settle(lo, hi, decided, result, progress, samples)
        result.share = share_replayed(certificate, CHECK, model, lo, hi, level, radius, system, result, progress)
    except Rejected as exc:
        result.failures.append(str(exc))
        return result
    assumed = system.rhs is None  # what the replay rested on, not what the certificate says
    result.claim = ("if the stated assumptions hold, " if assumed else "") + region_claim(level, radius, result.share)
    return result
