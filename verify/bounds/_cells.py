"""The cells of the region checks: sound decrease of V along the true closed loop and a certified
invariant sublevel set (every trajectory in it reaches the excluded ball: practical stability).

For each cell C of a partition of X, interval jets enclose ``Vdot(x) = gradV(x)^T f(x, u*(x))``
of the **true** system over the whole cell (mean-value refined, so the enclosure tightens
quadratically as cells shrink), and V over the cell. A cell is

* ``decrease`` when the upper bound of Vdot over C is < 0,
* ``fail`` when the rigorous enclosure of Vdot at the cell centre is >= 0 (a counterexample),
* ``unknown`` otherwise; unknown cells are split (in four in the plane; from three dimensions on,
  in two along the side whose halving most narrows the bound that limits them:
  :func:`split_axes`), those with the smallest lower bound of V first (they limit the certified
  level), until none limits it or the budget is spent.

Cells inside the excluded ball B (radius ``excluded_radius``) are not checked: near the
equilibrium Vdot tends to 0 and no finite partition proves strict decrease there. Once a level
is certified, :func:`refine_area` splits the cells across it, keeping every bound, so that more
of {V <= c} is counted in the lower bound of its area.

Region of attraction (Khalil, *Nonlinear Systems*, Thm. 4.1 / LaSalle): let ``c_X`` be a lower
bound of min V over the boundary of X and ``c_D`` a lower bound of V over every cell outside B
that is not proven ``decrease``. For ``c < min(c_X, c_D)``, the connected component Omega_c of
{V <= c} containing the origin lies inside X, and Vdot < 0 on Omega_c minus B. Hence every true
trajectory starting in Omega_c stays in Omega_c and reaches B; if moreover ``max_B V < c``, it then
stays in {V <= max_B V}.
"""
from __future__ import annotations

import hashlib
import io
import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from coils.systems import System
from verify.bounds import _enclosures as enc
from verify.arithmetic._extract import ModelSpec
from verify.arithmetic._interval import round_down, round_up
from verify.arithmetic._partition import bisect, grid_boxes, volume_lower
from verify._sampling import cells_per_dim
from verify.certificate._numbers import canonical, rounded_outward

DECREASE, FAIL, UNKNOWN, EXCLUDED = 0, 1, 2, 3


#: At most this many cells of each kind are listed in a certificate (the count of each kind is
#: always given in full). coils-refine samples new data in the listed cells.
LISTED_CELLS = 2000

#: Cells evaluated per refinement round from three dimensions on: at most this many chunks of
#: ``batch`` cells, which a cluster evaluates in parallel (:func:`verify._cell_pool.cell_pool`).
#: The chunks depend only on the count of cells (:func:`chunks`), so that the partition, and so
#: the certificate, does not depend on the number of workers. In the plane a round is one chunk
#: (four children of ``batch // 4`` cells).
ROUND_CHUNKS = 8

#: From three dimensions on, a set of cells is cut into :data:`ROUND_CHUNKS` equal chunks while
#: each still holds this many cells, so that a short round spreads over the workers too.
MIN_CHUNK = 256


@dataclass(frozen=True)
class GridCells:
    """Final partition: boxes, V bounds, Vdot upper bounds and cell states."""

    lo: np.ndarray
    hi: np.ndarray
    v_lo: np.ndarray
    v_hi: np.ndarray
    vdot_hi: np.ndarray
    state: np.ndarray
    on_boundary: np.ndarray
    out_of_time: bool
    cells_evaluated: int
    cell_budget_spent: bool = False  # stopped by max_cells while cells were still worth splitting
    split_axis: np.ndarray | None = None  # the side to halve each cell along (-1: its widest; split_axes)

    @property
    def budget_spent(self) -> bool:
        """Whether a time or cell budget, not the partition itself, ended the refinement."""
        return self.out_of_time or self.cell_budget_spent


def decrease_enclosure(spec: ModelSpec, system: System, lo: np.ndarray, hi: np.ndarray):
    """Bounds over boxes of V, of the true Vdot, and of Vdot at the box centres (rigorous), and
    the side to halve each box along (:func:`split_axes`, from the enclosures' slopes)."""
    n = spec.state_dim
    x2 = enc.variables(lo, hi, 2)
    v2 = enc.lyapunov(spec, x2)
    grad = enc.components(enc.gradient(v2, n))
    x1 = enc.first_order(x2)
    f = enc.components(enc.true_dynamics(system, x1, enc.controller(spec, x1)))
    vdot = grad[0] * f[0]
    for g_i, f_i in zip(grad[1:], f[1:]):
        vdot = vdot + g_i * f_i
    axes = split_axes(lo, hi, v2.grad.mag()[:, 0, :], vdot.grad.mag()[:, 0, :], vdot.val.hi[:, 0] < 0)
    return v2.val, vdot.val, vdot.centre.val, axes


#: Significant bits of the split scores compared by :func:`split_axes`: sides whose scores agree
#: to them are a tie (the first wins), so that the last bits of a CPU's kernels are unlikely to
#: pick another side, and so another partition and certificate (a score within a few ulps of a
#: step of this grid still can: as with the cells' own decisions, ``vdot_hi < 0``, no rounding
#: rules that out).
SPLIT_SCORE_BITS = 8


def split_axes(lo: np.ndarray, hi: np.ndarray, v_slope: np.ndarray, vdot_slope: np.ndarray,
               decreasing: np.ndarray) -> np.ndarray:
    """The side to halve each box along: the one whose width times the bound of the slope along
    it is largest (the smear heuristic of interval branch and bound: that side spreads the
    mean-value enclosure most), of Vdot where the decrease is not proven (the bound that keeps
    the cell unknown), of V where it is (such a cell is split for its bounds of V: on the boundary
    of X, next to the excluded ball or across the certified level). Scores are compared to
    :data:`SPLIT_SCORE_BITS` bits. Which side is halved never affects soundness."""
    scores = np.where(decreasing[:, None], v_slope, vdot_slope) * (hi - lo)
    scores = np.where(np.isfinite(scores), scores, np.finfo(float).max)
    mantissa, exponent = np.frexp(scores)
    return np.argmax(np.ldexp(np.floor(mantissa * 2**SPLIT_SCORE_BITS), exponent), axis=1)


def _inside_ball(lo: np.ndarray, hi: np.ndarray, radius: float) -> np.ndarray:
    """Boxes whose farthest point from the origin is within ``radius`` (rounded so as to err outward)."""
    far = np.maximum(np.abs(lo), np.abs(hi))
    return np.sqrt((far**2).sum(1)) * (1 + 1e-12) < radius


def _meets_ball(lo: np.ndarray, hi: np.ndarray, radius: float) -> np.ndarray:
    """Boxes with a point within ``radius`` of the origin (rounded so as to err toward meeting)."""
    near = np.clip(0.0, lo, hi)
    return np.sqrt((near**2).sum(1)) * (1 - 1e-12) <= radius


def ball_inside_box(lo, hi, radius: float) -> bool:
    """Whether the closed ball ``||x|| <= radius`` lies strictly inside the box ``[lo, hi]``
    (the region argument needs the ball, and so the origin, in the interior of X)."""
    return bool(np.all(np.asarray(lo) < -radius) and np.all(np.asarray(hi) > radius))


def split_cells(lo: np.ndarray, hi: np.ndarray, width: np.ndarray,
                axis: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The children of refined cells, sharing the cuts exactly: in the plane each cell in four;
    from three dimensions on, in two along ``axis`` (per cell; -1 or None: its widest side
    relative to ``width``, X's), so that the count of cells grows by one cell per split, not by 2^n."""
    return _split4(lo, hi) if lo.shape[1] <= 2 else bisect(lo, hi, width, axis)


def round_cells(dims: int, batch: int) -> int:
    """How many cells a refinement round evaluates (:data:`ROUND_CHUNKS`)."""
    return batch if dims <= 2 else ROUND_CHUNKS * batch


def chunks(count: int, batch: int, dims: int) -> list[slice]:
    """The chunks, of at most ``batch`` cells each, that ``count`` cells are evaluated in: in the
    plane ``batch`` at a time; from three dimensions on, equal ones (sizes differing by at most
    one), as many as ``batch`` needs and at least :data:`ROUND_CHUNKS` while each keeps
    :data:`MIN_CHUNK` cells. The enclosures are evaluated a chunk at a time (some of their
    roundings are decided per chunk), so the chunks must depend on the count alone."""
    if dims <= 2 or not count:
        return [slice(i, min(i + batch, count)) for i in range(0, count, batch)]
    parts = max(-(-count // batch), min(ROUND_CHUNKS, -(-count // MIN_CHUNK)))
    edges = [count * k // parts for k in range(parts + 1)]
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]


def _split4(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split boxes into 2^n (four in the plane), sharing the cuts exactly."""
    mid = 0.5 * (lo + hi)
    n = lo.shape[1]
    los, his = [], []
    for corner in range(2**n):
        pick = np.array([(corner >> j) & 1 for j in range(n)], bool)
        los.append(np.where(pick, mid, lo))
        his.append(np.where(pick, hi, mid))
    return np.vstack(los), np.vstack(his)


def classify_chunk(enclosure, lo: np.ndarray, hi: np.ndarray, excluded_radius: float):
    """Bounds of V, the upper bound of Vdot, the state of each box and the side to split it along
    (``enclosure`` as in :func:`check_cells`, evaluated on all the boxes at once; -1 where it
    names none): ``decrease`` where Vdot < 0 is proven, ``fail`` where Vdot >= 0 at the centre
    (outside the ball), ``excluded`` inside the ball, ``unknown`` otherwise."""
    v, vdot, centre, *named = enclosure(lo, hi)
    axes = named[0] if named and named[0] is not None else np.full(len(lo), -1)
    refuted = np.zeros(len(v.lo), bool) if centre is None else centre.lo[:, 0] >= 0
    middle = 0.5 * (lo + hi)  # a counterexample must lie outside the closed ball (its norm rounded to err inward)
    refuted &= ~_meets_ball(middle, middle, excluded_radius)
    state = np.where(vdot.hi[:, 0] < 0, DECREASE, np.where(refuted, FAIL, UNKNOWN))
    return (v.lo[:, 0], v.hi[:, 0], vdot.hi[:, 0], np.where(_inside_ball(lo, hi, excluded_radius), EXCLUDED, state),
            np.asarray(axes, np.int64))


def classify(enclosure, lo: np.ndarray, hi: np.ndarray, excluded_radius: float, batch: int = 2048):
    """:func:`classify_chunk` of the boxes, chunk by chunk (:func:`chunks`)."""
    parts = [classify_chunk(enclosure, lo[part], hi[part], excluded_radius)
             for part in chunks(len(lo), batch, lo.shape[1])]
    return tuple(np.concatenate(column) for column in zip(*parts))


class _Store:
    """The cells of a refinement in the order they were made, in columns that grow by doubling:
    a split marks its parent dead and appends the children, so a round costs its own cells, not
    a copy of the whole partition. The live cells in creation order are the partition a
    refinement that rebuilt its arrays each round (survivors first, children after) would hold."""

    def __init__(self, **columns: np.ndarray) -> None:
        self.size = len(next(iter(columns.values())))
        self._data = {name: np.array(column) for name, column in columns.items()}
        self._data["alive"] = np.ones(self.size, bool)

    def __getitem__(self, name: str) -> np.ndarray:
        return self._data[name][:self.size]

    def append(self, **columns: np.ndarray) -> None:
        count = len(next(iter(columns.values())))
        columns["alive"] = np.ones(count, bool)
        needed = self.size + count
        for name, values in columns.items():
            data = self._data[name]
            if needed > len(data):
                grown = np.empty((max(needed, 2 * len(data)), *data.shape[1:]), data.dtype)
                grown[:self.size] = data[:self.size]
                self._data[name] = data = grown
            data[self.size:needed] = values
        self.size = needed

    def live(self) -> dict[str, np.ndarray]:
        """Every column, live cells only, in creation order."""
        alive = self["alive"]
        return {name: self[name][alive] for name in self._data if name != "alive"}


def _lowest(values: np.ndarray, index: np.ndarray, count: int) -> np.ndarray:
    """The ``count`` entries of ``index`` with the smallest ``values``, in the order (and with the
    ties) of a stable sort: a partition first, so a round does not sort every candidate."""
    if len(index) > count:
        kth = np.partition(values, count - 1)[count - 1]
        keep = values <= kth
        index, values = index[keep], values[keep]
    return index[np.argsort(values, kind="stable")[:count]]


def closed_loop_enclosure(spec: ModelSpec, system: System):
    """The true closed loop's enclosure ``(lo, hi) -> (V, Vdot, Vdot at centres, split side)``
    (:func:`decrease_enclosure`)."""
    return lambda lo, hi: decrease_enclosure(spec, system, lo, hi)


def classify_closed_loop(spec: ModelSpec, system: System, lo: np.ndarray, hi: np.ndarray, excluded_radius: float,
                         batch: int = 2048):
    """:func:`classify` with the true closed loop's enclosure (:func:`closed_loop_enclosure`)."""
    return classify(closed_loop_enclosure(spec, system), lo, hi, excluded_radius, batch)


def check_cells(spec: ModelSpec, system: System, excluded_radius: float, *, target_level: float,
                initial: int = 32, rel_tol: float = 0.01, min_size: float = 1e-4, max_cells: int = 200_000,
                batch: int = 2048, deadline: float | None = None, progress=None,
                enclosure=None, start: GridCells | None = None, stop_when_capped: bool = False,
                ball_floor: float | None = None, pool=None) -> GridCells:
    """Adaptive partition of X with every cell outside the excluded ball classified.

    ``enclosure(lo, hi) -> (V, Vdot, Vdot at centres or None[, split side per box])`` encloses V
    and an upper bound of the decrease over boxes; the default is the true closed loop's (:func:`decrease_enclosure`),
    which ``pool`` (:func:`verify._cell_pool.cell_pool`), if given, evaluates on a cluster, chunk by
    chunk of ``batch`` cells: the same chunks as here, so the same bounds.
    The partition starts from ``initial`` cells per dimension, fewer from three dimensions on
    (at most ``initial^2`` cells: :func:`verify._sampling.cells_per_dim`).

    Refinement splits (:func:`split_cells`) the cells that limit the certified level (boundary
    cells and unproven cells below the sampled level and below V on every cell with a proven
    counterexample at its centre, which is not refined), and the cells meeting the excluded
    ball B, wider than B, whose upper bound of V reaches the sampled level (the claim needs V on
    B below the level; such coarse cells, as the first ones are in four dimensions, overestimate
    it),
    smallest lower bound of V first, at most :func:`round_cells` children a round, until the
    level is within ``rel_tol`` of ``target_level`` (the sampled level, an estimate), the sampled
    level shows that no region can be certified, no limiting cell is larger than ``min_size``
    times the width of X, or a budget is spent. The estimate only steers the effort; the level
    is always the bound's.

    ``start`` continues from an earlier partition (of the same enclosure) made for a ball no
    larger than this one: its cells keep their bounds, those now inside the ball are excluded,
    and its evaluated cells count against ``max_cells``. A cell excluded by a larger ball was
    never classified, so a ``start`` with an excluded cell not inside this ball is refused
    (ValueError): it would count as decided. With ``stop_when_capped`` (for a
    ``target_level`` of infinity) no cell is split whose V lies above a further cap of the level:
    the lower bound of V on an unproven cell too small to split, and the upper bound of V on a
    boundary cell whose V is known within ``rel_tol`` (such a cell is not split either: it would
    gain less). With ``ball_floor``, a lower bound of max_B V (:func:`ball_value_lower`; for the
    true closed loop's enclosure, whose failing cells hold a counterexample at their centre),
    refinement stops once :func:`refutation` shows that no level can be certified.
    """
    x_lb, x_ub = np.asarray(system.x_lb, float), np.asarray(system.x_ub, float)
    smallest = min_size * (x_ub - x_lb)
    evaluate = _evaluator(_classifier(spec, system, excluded_radius, batch, enclosure, pool), x_lb, x_ub,
                          excluded_radius, smallest)
    if start is None:
        cells = _Store(**evaluate(*grid_boxes(x_lb, x_ub, cells_per_dim(initial, len(x_lb)))))
        evaluated = cells.size
    else:
        cells, evaluated = _continued(start, excluded_radius, smallest), start.cells_evaluated
    parents = round_cells(len(x_lb), batch) // (4 if len(x_lb) <= 2 else 2)
    out_of_time, cell_budget_spent = False, False
    while (candidates := _to_split(cells, target_level, excluded_radius, rel_tol, stop_when_capped,
                                   ball_floor)).size:
        if evaluated >= max_cells:
            cell_budget_spent = True
            break
        if _past(deadline):
            out_of_time = True
            break
        take = _lowest(cells["v_lo"][candidates], candidates, parents)
        children = evaluate(*split_cells(cells["lo"][take], cells["hi"][take], x_ub - x_lb, cells["axis"][take]))
        cells["alive"][take] = False
        cells.append(**children)
        evaluated += len(children["lo"])
        if progress is not None:
            progress(len(children["lo"]))
    return _grid_cells(cells, out_of_time, evaluated, cell_budget_spent)


def refine_area(spec: ModelSpec, system: System, cells: GridCells, excluded_radius: float, *, max_cells: int,
                rel_tol: float = 0.01, batch: int = 2048, deadline: float | None = None, progress=None,
                enclosure=None, pool=None) -> GridCells:
    """Raise the lower bound of the certified set's area (:func:`certified_region`) without
    changing its level: split the cells that straddle the level (Vdot < 0 proven, ``V_lo <= c <
    V_hi``), the largest first, at most :func:`round_cells` children a round, along the side that
    spreads V's bounds most (:func:`split_axes`; in four in the plane).

    A child lies in its parent, so the parent's bounds hold on it too: each child keeps the
    tighter of its own and its parent's bounds of V and of Vdot (a NaN bound yields to the other),
    and so its proven decrease (a child whose own enclosure refutes the decrease at its centre
    stays ``fail``: both cannot be sound, and the level then falls as it must). The cells split
    are never boundary cells nor meet the excluded ball (their V is below c there, above it on
    the boundary), so neither the level nor ``inner_level`` changes; the cells with
    ``V_hi <= c`` can only grow. The pass ends when no cell straddles the level, a round raises
    the area by less than ``rel_tol`` of it, or the cells it evaluated reach those of the
    refinement before it (at most twice the cells in all) or ``max_cells``. If the deadline
    passes before the pass ends, its work is dropped and ``cells`` is returned marked out of
    time: the check is then inconclusive, as with any spent time budget, with the region the
    refinement proved; a pass cut where the clock stopped would give a certificate that depends
    on the machine's speed without saying so.
    ``enclosure`` is as in :func:`check_cells` (default: the true closed loop's, or ``pool``).
    A partition that certifies no level is returned as it is.
    """
    region = certified_region(cells, excluded_radius)
    if not (np.isfinite(region.level) and region.level > region.inner_level) or cells.out_of_time:
        return cells
    x_lb, x_ub = np.asarray(system.x_lb, float), np.asarray(system.x_ub, float)
    no_floor = np.zeros_like(x_lb)  # the "large" column is the refinement's size floor; the pass has none
    evaluate = _evaluator(_classifier(spec, system, excluded_radius, batch, enclosure, pool), x_lb, x_ub,
                          excluded_radius, no_floor)
    store, evaluated = _continued(cells, excluded_radius, no_floor), cells.cells_evaluated
    allowed = min(max_cells, 2 * cells.cells_evaluated)
    parts = 4 if len(x_lb) <= 2 else 2  # children per split (split_cells)
    area = region.area_lower
    while evaluated + parts <= allowed:
        straddling = np.flatnonzero(store["alive"] & (store["state"] == DECREASE) & (store["v_lo"] <= region.level)
                                    & (store["v_hi"] > region.level))
        if not straddling.size:
            break
        if _past(deadline):
            return replace(cells, out_of_time=True)
        volume = np.prod(store["hi"][straddling] - store["lo"][straddling], axis=1)
        take = straddling[np.argsort(-volume, kind="stable")[:min(round_cells(len(x_lb), batch),
                                                                  allowed - evaluated) // parts]]
        children = evaluate(*split_cells(store["lo"][take], store["hi"][take], x_ub - x_lb, store["axis"][take]))
        parent = np.tile(take, len(children["lo"]) // len(take))  # split_cells stacks the parts: child k of i at k len + i
        children["v_lo"] = np.fmax(children["v_lo"], store["v_lo"][parent])
        children["v_hi"] = np.fmin(children["v_hi"], store["v_hi"][parent])
        children["vdot_hi"] = np.fmin(children["vdot_hi"], store["vdot_hi"][parent])
        children["state"] = np.where(np.isin(children["state"], (EXCLUDED, FAIL)), children["state"], DECREASE)
        store["alive"][take] = False
        store.append(**children)
        evaluated += len(children["lo"])
        if progress is not None:
            progress(len(children["lo"]))
        gained = certified_region(_grid_cells(store, False, evaluated, False), excluded_radius).area_lower
        if gained - area < rel_tol * area:
            break
        area = gained
    if _past(deadline):
        return replace(cells, out_of_time=True)
    return _grid_cells(store, cells.out_of_time, evaluated, cells.cell_budget_spent)


def _past(deadline: float | None) -> bool:
    """Whether the monotonic clock is past ``deadline`` (None: no deadline)."""
    return deadline is not None and time.monotonic() > deadline


def _grid_cells(store: _Store, out_of_time: bool, evaluated: int, cell_budget_spent: bool) -> GridCells:
    """The live cells of ``store`` as the partition a refinement returns."""
    final = store.live()
    return GridCells(final["lo"], final["hi"], final["v_lo"], final["v_hi"], final["vdot_hi"], final["state"],
                     final["boundary"], out_of_time, evaluated, cell_budget_spent, final["axis"])


def _classifier(spec: ModelSpec, system: System, excluded_radius: float, batch: int, enclosure, pool):
    """``classify_all(lo, hi)`` of :func:`check_cells`: with ``enclosure``, else on the ``pool``,
    else the true closed loop's here."""
    if enclosure is not None:
        return lambda a, b: classify(enclosure, a, b, excluded_radius, batch)
    if pool is not None:
        return lambda a, b: pool.classify(spec, system, a, b, excluded_radius, batch)
    return lambda a, b: classify_closed_loop(spec, system, a, b, excluded_radius, batch)


def _evaluator(classify_all, x_lb: np.ndarray, x_ub: np.ndarray, excluded_radius: float, smallest: np.ndarray):
    """``evaluate(lo, hi)``: the columns of :class:`_Store` of new cells, classified."""

    def evaluate(a, b) -> dict[str, np.ndarray]:
        v_lo, v_hi, vdot_hi, state, axis = classify_all(a, b)
        return {"lo": a, "hi": b, "v_lo": v_lo, "v_hi": v_hi, "vdot_hi": vdot_hi, "state": state, "axis": axis,
                "boundary": np.any((a <= x_lb) | (b >= x_ub), axis=1), "in_ball": _meets_ball(a, b, excluded_radius),
                "large": np.any(b - a > smallest, axis=1)}

    return evaluate


def _continued(start: GridCells, excluded_radius: float, smallest: np.ndarray) -> _Store:
    """The cells of an earlier partition, with those now inside the (larger) ball excluded; a
    partition excluded by a larger ball is refused (its excluded cells were never checked)."""
    lo, hi = start.lo, start.hi
    inside = _inside_ball(lo, hi, excluded_radius)
    if np.any((start.state == EXCLUDED) & ~inside):
        raise ValueError("check_cells: start was excluded from a larger ball than excluded_radius")
    state = np.where(inside, EXCLUDED, start.state)
    axis = np.full(len(lo), -1) if start.split_axis is None else start.split_axis
    return _Store(lo=lo, hi=hi, v_lo=start.v_lo, v_hi=start.v_hi, vdot_hi=start.vdot_hi, state=state, axis=axis,
                  boundary=start.on_boundary, in_ball=_meets_ball(lo, hi, excluded_radius),
                  large=np.any(hi - lo > smallest, axis=1))


def _to_split(cells: _Store, target_level: float, excluded_radius: float, rel_tol: float,
              stop_when_capped: bool, ball_floor: float | None) -> np.ndarray:
    """The cells that the next round of :func:`check_cells` may split (its docstring); none once
    the level is close enough to the sampled level, or sampling (an estimate) or, given
    ``ball_floor``, a counterexample (:func:`refutation`) shows nothing can be certified."""
    alive, state, v_lo, v_hi = cells["alive"], cells["state"], cells["v_lo"], cells["v_hi"]
    if ball_floor is not None and refutation(state[alive], v_lo[alive], v_hi[alive], ball_floor) is not None:
        return np.zeros(0, int)
    boundary = cells["boundary"]
    limiting = alive & ((boundary & (state != EXCLUDED)) | (state == UNKNOWN) | (state == FAIL))
    level = float(v_lo[limiting].min()) if limiting.any() else np.inf
    in_ball = alive & cells["in_ball"]
    inner = float(v_hi[in_ball].max()) if in_ball.any() else 0.0
    large = cells["large"]
    ball_limits = in_ball & (v_hi >= target_level)  # cells wider than B overestimate V on it: split them
    wide = np.flatnonzero(ball_limits)
    ball_limits[wide] = np.any(cells["hi"][wide] - cells["lo"][wide] > excluded_radius, axis=1)
    if level >= (1 - rel_tol) * target_level or (target_level <= inner and not ball_limits.any()):
        return np.zeros(0, int)  # close enough to the sampled level, or sampling shows nothing can be certified
    settled = state == FAIL
    cap = float(v_lo[alive & settled].min(initial=np.inf))  # the level never exceeds V on a counterexample
    if stop_when_capped:  # nor the V of these cells
        tight = alive & boundary & (state != EXCLUDED) & (v_hi - v_lo <= rel_tol * np.abs(v_hi))
        stuck = alive & (state == UNKNOWN) & ~large
        cap = min(cap, float(v_lo[stuck].min(initial=np.inf)), float(v_hi[tight].min(initial=np.inf)))
        settled |= tight
    return np.flatnonzero((limiting & ~settled & large & (v_lo < min(target_level, cap))) | ball_limits)


def refutation(state: np.ndarray, v_lo: np.ndarray, v_hi: np.ndarray,
               ball_floor: float) -> tuple[float, float] | None:
    """Where the grid check's cells show that no sublevel set can be certified: ``(a, b)`` with
    ``a`` the upper bound of V over a failing cell (so V <= a at its centre, a counterexample
    outside the closed excluded ball B: the true Vdot >= 0 there) below ``b``, the larger of
    ``ball_floor`` and the lower bounds of V over cells inside B (so max_B V >= b); else None.
    A certified level c exceeds max_B V, so {V <= c} would hold that counterexample: no
    refinement certifies any level. (This rests on :func:`certified_region` capping the level by
    every failing and unproven cell, not only by those of the origin's component: the cell that
    holds the counterexample is never proven, whatever its component.)"""
    failing = v_hi[state == FAIL]
    floor = float(v_lo[state == EXCLUDED].max(initial=ball_floor))
    if failing.size and failing.min() < floor:  # False where a bound is NaN: no claim
        return float(failing.min()), floor
    return None


#: Points, on a sphere just inside the excluded ball, at which :func:`ball_value_lower` bounds V.
BALL_POINTS = 4096


def ball_value_lower(spec: ModelSpec, radius: float, seed: int = 0) -> float:
    """A lower bound of max V over the ball ``||x|| <= radius``: the largest rigorous lower bound
    of V at :data:`BALL_POINTS` points of the ball (normal directions drawn with ``seed``, scaled
    to ``(1 - 1e-6) radius``; those not surely inside the ball, as :func:`_inside_ball` decides
    it, are dropped), or -inf: none for a radius below 1e-100, where the squares underflow."""
    if not radius >= 1e-100:
        return -np.inf
    directions = np.random.default_rng(seed).normal(size=(BALL_POINTS, spec.state_dim))
    points = directions * ((1 - 1e-6) * radius / np.linalg.norm(directions, axis=1, keepdims=True))
    points = points[_inside_ball(points, points, radius)]
    if not len(points):
        return -np.inf
    return float(enc.lyapunov(spec, enc.point_jet(points)).val.lo.max())


@dataclass(frozen=True)
class Region:
    """The certified sublevel set and what it rests on."""

    level: float            # c: every cell meeting {V <= c} outside B is proven decreasing
    inner_level: float      # upper bound of V over the whole excluded ball B
    area_lower: float       # lower bound of the area of the cells with V_hi <= c connected to B (inside Omega_c)
    limiting: str           # what bounds c: "boundary of X", "failing cell", "unproven cell"


def certified_region(cells: GridCells, excluded_radius: float) -> Region:
    """Largest certified level c and a sound lower bound of the area of Omega_c (module docstring).

    c lies strictly below V's lower bound on every boundary cell of X outside B and on every
    failing or unproven cell; ``inner_level`` bounds V over every cell that meets the closed ball
    B, so the claim needs ``c > inner_level``. Where B is not strictly inside X (the origin on or
    outside its boundary, or X thinner than B) no level is certified. The area counts only the
    cells with V <= c throughout that are connected to B through such cells: the component of
    the origin.
    """
    x_lo, x_hi = cells.lo.min(0), cells.hi.max(0)
    if not ball_inside_box(x_lo, x_hi, excluded_radius):
        return Region(-np.inf, np.inf, 0.0, "excluded ball not strictly inside X")
    boundary_level = cells.v_lo[cells.on_boundary & (cells.state != EXCLUDED)]
    c_x = float(boundary_level.min()) if boundary_level.size else np.inf
    fail = cells.v_lo[cells.state == FAIL]
    unknown = cells.v_lo[cells.state == UNKNOWN]
    c_f = float(fail.min()) if fail.size else np.inf
    c_u = float(unknown.min()) if unknown.size else np.inf
    level = canonical(float(round_down(min(c_x, c_f, c_u))), "lower_bound")  # the same on every CPU
    limiting = ["boundary of X", "failing cell", "unproven cell"][int(np.argmin([c_x, c_f, c_u]))]
    in_ball = _meets_ball(cells.lo, cells.hi, excluded_radius)
    inner_level = canonical(float(round_up(cells.v_hi[in_ball].max())), "upper_bound") if in_ball.any() else 0.0
    inside = _component(cells.lo, cells.hi, cells.v_hi <= level, in_ball)
    return Region(level, inner_level, volume_lower(cells.lo[inside], cells.hi[inside]), limiting)


def touching_pairs(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Index pairs ``(i, j)``, ``i != j``, of the boxes that share at least a point, compared
    exactly on the stored bounds.

    Candidates come class by class of boxes of about equal size (a k-d tree of the centres,
    scaled to the boxes' hull, per class): two boxes that touch have centres within half their
    summed widths of each other along every axis, so a query of each pair of classes at the
    largest such distance (with slack for the rounding of the scaled centres) finds every
    touching pair; the exact test then keeps only those. Unlike one query at the widest box's
    size, a small box is not compared with every small box within a large box's reach.
    """
    if len(lo) < 2:
        return np.zeros((0, 2), dtype=np.intp)
    scale = hi.max(0) - lo.min(0)
    width = (hi - lo) / scale
    _, label = np.unique(np.round(np.log2(width), 6), axis=0, return_inverse=True)
    label = label.ravel()
    members = [np.flatnonzero(label == k) for k in range(label.max() + 1)]
    reach = np.array([width[m].max(0) for m in members])  # the widest box of each class, per axis
    centre = 0.5 * (lo + hi) / scale
    trees = [cKDTree(centre[m]) for m in members]
    found = []
    for a, tree_a in enumerate(trees):
        for b in range(a, len(trees)):
            radius = 0.5 * float((reach[a] + reach[b]).max()) * (1 + 1e-9)
            if a == b:
                pairs = tree_a.query_pairs(radius, p=np.inf, output_type="ndarray")
                first, second = members[a][pairs[:, 0]], members[a][pairs[:, 1]]
            else:
                near = tree_a.sparse_distance_matrix(trees[b], radius, p=np.inf, output_type="ndarray")
                first, second = members[a][near["i"]], members[b][near["j"]]
            touch = np.all((lo[first] <= hi[second]) & (lo[second] <= hi[first]), axis=1)
            found.append(np.stack([first[touch], second[touch]], axis=1))
    return np.concatenate(found)


def _component(lo: np.ndarray, hi: np.ndarray, selected: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """The selected boxes connected to a selected seed box through selected boxes that touch
    (share at least a point, compared exactly on the stored bounds: :func:`touching_pairs`)."""
    index = np.flatnonzero(selected)
    member = np.zeros(len(lo), dtype=bool)
    if not index.size:
        return member
    pairs = touching_pairs(lo[index], hi[index])
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(index), len(index)))
    _, labels = connected_components(graph, directed=False)
    member[index] = np.isin(labels, labels[seeds[index]])
    return member


#: Columns of a proof file after the n lower and n upper corners of each cell.
PROOF_COLUMNS = ("state", "v_lo", "v_hi", "vdot_hi")
STATE_NAMES = {DECREASE: "decrease", FAIL: "fail", UNKNOWN: "unknown", EXCLUDED: "excluded"}

#: Significant bits (of float64's 53) of the prover's bounds in a proof file, about three decimal
#: digits: the file, and so its hash in the certificate, is then the same on every CPU, although
#: the bounds' last bits are not (:mod:`verify.certificate._numbers`).
PROOF_BOUND_BITS = 10


def proof_file(cells: GridCells, samples: np.ndarray | None = None) -> bytes:
    """Every cell as a row ``[*lo, *hi, state, v_lo, v_hi, vdot_hi]`` of a float64 ``.npy`` file
    (deterministic bytes: no pickle, no timestamp), and with ``samples`` (one dataset row per cell,
    -1 for none) a last column ``sample``: the proof that an independent checker replays
    without trusting any of its bounds. The corners are exact; the prover's bounds are rounded
    outward to :data:`PROOF_BOUND_BITS` bits (:func:`rounded_outward`)."""
    columns = [cells.state.astype(np.float64),
               rounded_outward(cells.v_lo, PROOF_BOUND_BITS, up=False),
               rounded_outward(cells.v_hi, PROOF_BOUND_BITS, up=True),
               rounded_outward(cells.vdot_hi, PROOF_BOUND_BITS, up=True)]
    if samples is not None:
        columns.append(np.asarray(samples, dtype=np.float64))
    rows = np.hstack([cells.lo, cells.hi, np.stack(columns, axis=1)])
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(rows, dtype="<f8"), allow_pickle=False)
    return buffer.getvalue()


def proof_record(check: str, suffix: str, proof: bytes, cells: GridCells, extra_columns: tuple[str, ...] = ()) -> dict:
    """The certificate's record of a region check's proof file (:func:`proof_file`): where it
    lies, its SHA-256, its cells, columns and state codes, and how to replay it."""
    n = cells.lo.shape[1]
    return {"file": f"CERTIFICATE.{check}.{suffix} (beside CERTIFICATE.json)",
            "sha256": hashlib.sha256(proof).hexdigest(), "cells": len(cells.lo),
            "columns": [*(f"lo_{i}" for i in range(n)), *(f"hi_{i}" for i in range(n)), *PROOF_COLUMNS,
                        *extra_columns],
            "states": {name: float(code) for code, name in STATE_NAMES.items()},
            "replay": "coils-check CERTIFICATE.json"}


def listed_cells(cells: GridCells, mask: np.ndarray) -> list[list[float]]:
    """The cells selected by ``mask`` as ``[*lo, *hi]`` rows, at most :data:`LISTED_CELLS` of
    them, lowest lower bound of V first (the cells that limit a certified level)."""
    index = np.flatnonzero(mask)
    index = index[np.argsort(cells.v_lo[index], kind="stable")][:LISTED_CELLS]
    return np.hstack([cells.lo[index], cells.hi[index]]).tolist()


@dataclass(frozen=True)
class ShellCells:
    """The cells covering the shell between two balls, each classified as in the grid check."""

    state_counts: dict
    cells_evaluated: int
    out_of_time: bool
    cell_budget_spent: bool

    @property
    def proven(self) -> bool:
        """Vdot < 0 proven on every cell that meets the outer ball and is not inside the inner."""
        return self.state_counts.get("fail", 0) == 0 and self.state_counts.get("unknown", 0) == 0


def shell_cells(spec: ModelSpec, system: System, inner_radius: float, outer_radius: float, *, initial: int = 16,
                min_size: float = 1e-4, max_cells: int = 50_000, batch: int = 2048,
                deadline: float | None = None) -> ShellCells:
    """Prove the true Vdot < 0 on the closed shell ``inner_radius <= ||x|| <= outer_radius``.

    The box ``[-outer, outer]^n`` is split into ``initial^n`` cells (at most ``initial^2``:
    :func:`verify._sampling.cells_per_dim`); those that meet the outer
    ball and are not wholly inside the inner one are enclosed (:func:`decrease_enclosure`), and
    unproven ones split (:func:`split_cells`) until every cell is proven, one is refuted at its
    centre (outside the inner ball), no unproven cell is larger than ``min_size`` times the
    box, or a budget is spent.
    """
    n = spec.state_dim
    edge = np.full(n, float(outer_radius))
    lo, hi = grid_boxes(-edge, edge, cells_per_dim(initial, n))
    smallest = min_size * 2 * outer_radius
    enclose = closed_loop_enclosure(spec, system)
    evaluated, out_of_time, spent = 0, False, False
    proven_count, failed = 0, 0
    while True:
        keep = _meets_ball(lo, hi, outer_radius) & ~_inside_ball(lo, hi, inner_radius)
        lo, hi = lo[keep], hi[keep]
        if not len(lo):
            break
        state = classify(enclose, lo, hi, inner_radius, batch)[3]  # nothing left inside the inner ball
        proven_count += int((state == DECREASE).sum())
        failed += int((state == FAIL).sum())
        evaluated += len(lo)
        lo, hi = lo[state == UNKNOWN], hi[state == UNKNOWN]
        if failed or not len(lo) or np.all(hi - lo <= smallest):
            break
        if evaluated + (2**n if n <= 2 else 2) * len(lo) > max_cells:
            spent = True
            break
        if _past(deadline):
            out_of_time = True
            break
        lo, hi = split_cells(lo, hi, 2 * edge)
    counts = {"decrease": proven_count, "fail": failed, "unknown": int(len(lo))}
    return ShellCells(counts, evaluated, out_of_time, spent)
