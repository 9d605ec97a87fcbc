"""Cells of the grid check per second on one process and on a Dask cluster, the cost to certify
against the number of states, and the cells a refuted decrease no longer costs.

    PYTHONPATH=. python bench/cells.py                      # both parts
    PYTHONPATH=. python bench/cells.py --part workers --model reports/cartpole/model.pt --system cartpole
    PYTHONPATH=. python bench/cells.py --part dimensions
    PYTHONPATH=. python bench/cells.py --part refuted       # the bundled cart-pole
    PYTHONPATH=. python bench/cells.py --part splits        # the bundled (refined) unicycle

1. ``workers``: one refinement of the grid check's cells (``verify.bounds._cells.check_cells``,
   ``--cells`` cells of the true closed loop) in this process (the baseline), then with its
   rounds' chunks as tasks on a LocalCluster of 1 and of 2 single-threaded workers
   (``verify._cell_pool.CellPool``), in the same run. This process is single-threaded, as
   coils-verify's are (``coils.commandline.single_threaded``: BLAS threads waiting here for
   work would take the workers' cores), and each run is preceded by an untimed one on a tenth
   of the cells, so that every process has imported everything and made its first calls. The
   partitions must be identical (checked); printed: seconds, cells per second, cells per second
   per worker, speed-up over one worker.
   Default model: the all-zero model of ``LINEAR4`` below (the bundled cart-pole's when given).
2. ``dimensions``: for n = 2 to ``--max-states`` (default 4) the closed form ``LINEAR<n>``
   (xdot = A x + e_1 u with A + A^T = -2 I) with the all-zero model (V = eps_pd ||x||^2, u* = 0, so
   Vdot = -2 eps_pd ||x||^2): the cells, seconds and peak memory of the grid check's refinement
   until its level is within 1% of the exact one (eps_pd: the ball inscribed in X), in one
   process, with each cell halved where its limiting bound spreads most (the enclosure names the
   side: ``verify.bounds._cells.split_axes``) and, as the baseline in the same run, along its
   widest side (the same enclosure naming none), the baseline up to ``--baseline-states``
   (default 4: it needs 2e6 cells at n = 4); then the growth per added state.
3. ``refuted``: the grid check's refinement of a model whose decrease is refuted below V on the
   excluded ball (default: the bundled cart-pole), as the grid check runs it (its sampled level,
   its cell budget, one process), without a floor of max_B V (the baseline: refinement as before
   the stop) and with :func:`verify.bounds._cells.ball_value_lower` (it stops at the refutation);
   printed: cells, seconds and whether a level is certified, for both.

4. ``splits``: the grid check's refinement of a bundled model (default: the refined unicycle) as
   the grid check runs it (its sampled level, its cell budget, the floor of max_B V, one process),
   three ways in one run: the baseline (each cell halved along its widest side, no area pass: the
   check before both), each cell halved where its enclosure names (``split_axes``), and that
   followed by the area pass (``refine_area``: the check now); printed: cells, seconds, the level
   and the lower bound of the certified share of X.

The load average is printed with every figure: measure on a quiet machine before quoting one.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests" / "verify")]

import coils  # noqa: E402
from coils.commandline import single_threaded  # noqa: E402
from grid_fixtures import zero_model  # noqa: E402  (V = eps_pd ||x||^2 and u* = 0 exactly)
from verify._cell_pool import CellPool  # noqa: E402
from verify._cluster import cluster_client  # noqa: E402
from verify.arithmetic._extract import model_spec  # noqa: E402
from verify.arithmetic._partition import share_lower  # noqa: E402
from verify.bounds._cells import (ball_value_lower, certified_region, check_cells, decrease_enclosure,  # noqa: E402
                                 refine_area, refutation)
from verify.checks._grid import sampled_level  # noqa: E402
from verify._settings import VerifySettings  # noqa: E402


def _linear_rhs(x, u, m, p):
    n = len(x)
    out = []
    for i in range(n):  # A = -I + S, S skew-symmetric with +-0.5 on the off-diagonals
        value = -x[i]
        if i + 1 < n:
            value = value + 0.5 * x[i + 1]
        if i > 0:
            value = value - 0.5 * x[i - 1]
        out.append(value + u[0] if i == 0 else value)
    return out


def _linear(n: int) -> coils.System:
    return coils.System(name=f"linear{n}", formula="xdot = A x + e_1 u, A + A^T = -2 I", x_lb=(-1.0,) * n,
                        x_ub=(1.0,) * n, u_lim=(1.0,), rhs=_linear_rhs)


LINEAR4 = _linear(4)  # the workers part's default, loaded by name on every worker


def load() -> str:
    return "load " + " ".join(f"{value:.2f}" for value in os.getloadavg())


def refine(model: coils.CoILSModel, cells: int, pool=None):
    start = time.perf_counter()
    result = check_cells(model_spec(model), model.system, 0.05 * model.system.half_width, target_level=np.inf,
                         max_cells=cells, pool=pool)
    return result, time.perf_counter() - start


def workers_part(model: coils.CoILSModel, cells: int) -> None:
    print(f"cells of {model.system.name} ({model.system.state_dim} states), budget {cells} cells; {load()}")
    refine(model, cells // 10)  # warm-up, as on each cluster below
    baseline, seconds = refine(model, cells)
    print(f"  this process      : {seconds:7.1f} s  {baseline.cells_evaluated / seconds:8.0f} cells/s  ({load()})")
    one = None
    for workers in (1, 2):
        with cluster_client(workers, None) as client:  # coils-verify's LocalCluster
            refine(model, cells // 10, CellPool(client))  # warm-up: imports and first calls on the workers
            result, seconds = refine(model, cells, CellPool(client))
        same = all(np.array_equal(getattr(result, k), getattr(baseline, k)) for k in ("lo", "hi", "v_lo", "vdot_hi"))
        if not same:
            raise SystemExit("the cluster's partition differs from the single process's")
        rate = result.cells_evaluated / seconds
        one = one or rate
        print(f"  {workers} worker{'s' if workers > 1 else ' '}         : {seconds:7.1f} s  {rate:8.0f} cells/s  "
              f"{rate / workers:8.0f} per worker  speed-up {rate / one:.2f}x over one worker  (same partition; {load()})")


def widest_side(spec, system: coils.System):
    """The true closed loop's enclosure naming no side to split: the baseline halves the widest."""
    return lambda lo, hi: decrease_enclosure(spec, system, lo, hi)[:3]


def dimensions_part(max_states: int, baseline_states: int) -> None:
    rows = {"named side": [], "widest side": []}
    for n in range(2, max_states + 1):
        system = _linear(n)
        model = zero_model(system)
        spec = model_spec(model)
        exact = model.config.eps_pd  # min of V = eps_pd ||x||^2 on the boundary of [-1, 1]^n
        for name, enclosure in (("named side", None), ("widest side", widest_side(spec, system))):
            if name == "widest side" and n > baseline_states:
                continue
            tracemalloc.start()
            start = time.perf_counter()
            cells = check_cells(spec, system, 0.05, target_level=exact, max_cells=50_000_000, enclosure=enclosure)
            seconds = time.perf_counter() - start
            peak = tracemalloc.get_traced_memory()[1] / 2**30
            tracemalloc.stop()
            level = certified_region(cells, 0.05).level
            rows[name].append((n, cells.cells_evaluated))
            print(f"  n = {n} {name:11s}: {cells.cells_evaluated:9d} cells  {seconds:7.1f} s  peak {peak:.2f} GB "
                  f"(numpy's)  level {level:.4f} ({100 * level / exact:.1f}% of the exact {exact})  ({load()})",
                  flush=True)
    for name, done in rows.items():
        if len(done) > 1:
            growth = (done[-1][1] / done[0][1]) ** (1 / (done[-1][0] - done[0][0]))
            steps = ", ".join(f"{b[1] / a[1]:.1f}x" for a, b in zip(done, done[1:]))
            print(f"  {name}: {growth:.1f}x cells per added state from n = {done[0][0]} to {done[-1][0]} ({steps})")


def refuted_part(model: coils.CoILSModel) -> None:
    system, settings = model.system, VerifySettings()
    spec, excluded = model_spec(model), settings.excluded_fraction * system.half_width
    target, budget = sampled_level(model, system, excluded), settings.grid_cells(system.state_dim)
    print(f"the grid check's refinement of {system.name} ({system.state_dim} states), sampled level {target:.4g}, "
          f"budget {budget} cells; {load()}")
    for name, floor in (("baseline (no floor)", None), ("floor of max_B V", ball_value_lower(spec, excluded))):
        start = time.perf_counter()
        cells = check_cells(spec, system, excluded, target_level=target, max_cells=budget, ball_floor=floor)
        seconds = time.perf_counter() - start
        region = certified_region(cells, excluded)
        found = refutation(cells.state, cells.v_lo, cells.v_hi, -np.inf if floor is None else floor)
        print(f"  {name:20s}: {cells.cells_evaluated:8d} cells  {seconds:7.1f} s  certified: "
              f"{region.level > region.inner_level}  refutation (V at the counterexample <=, on the ball >=): "
              f"{found}  ({load()})", flush=True)


def splits_part(model: coils.CoILSModel) -> None:
    system, settings = model.system, VerifySettings()
    spec, excluded = model_spec(model), settings.excluded_fraction * system.half_width
    target, budget = sampled_level(model, system, excluded), settings.grid_cells(system.state_dim)
    floor = ball_value_lower(spec, excluded)
    print(f"the grid check's refinement of {system.name} ({system.state_dim} states), sampled level {target:.4g}, "
          f"budget {budget} cells; {load()}")
    for name, enclosure, area_pass in (("baseline: widest side", widest_side(spec, system), False),
                                       ("named side", None, False), ("named side + area pass", None, True)):
        start = time.perf_counter()
        cells = check_cells(spec, system, excluded, target_level=target, max_cells=budget, ball_floor=floor,
                            enclosure=enclosure)
        if area_pass:
            cells = refine_area(spec, system, cells, excluded, max_cells=budget)
        seconds = time.perf_counter() - start
        region = certified_region(cells, excluded)
        share = share_lower(region.area_lower, system.x_lb, system.x_ub) if region.level > region.inner_level else 0.0
        print(f"  {name:24s}: {cells.cells_evaluated:8d} cells  {seconds:7.1f} s  level {region.level:.6g}  "
              f"certified share of X at least {100 * share:.2f}% (rounded to nearest here)  ({load()})", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--part", choices=("workers", "dimensions", "refuted", "splits", "both"), default="both")
    parser.add_argument("--model", help="a model file (default: the zero model of LINEAR4; for refuted the bundled "
                                        "cart-pole's)")
    parser.add_argument("--system", help="its system (bundled name or path.py:NAME)")
    parser.add_argument("--cells", type=int, default=200_000)
    parser.add_argument("--max-states", type=int, default=4, help="dimensions: the largest n")
    parser.add_argument("--baseline-states", type=int, default=4, help="dimensions: the largest n of the baseline")
    args = parser.parse_args()
    single_threaded()
    print(f"cores: {os.cpu_count()}; {load()}")
    if args.part in ("workers", "both"):
        model = (coils.load_model(args.model, args.system).double().eval() if args.model
                 else zero_model(coils.get_system(f"{Path(__file__).resolve()}:LINEAR4")))
        workers_part(model, args.cells)
    if args.part in ("dimensions", "both"):
        dimensions_part(args.max_states, args.baseline_states)
    if args.part == "refuted":
        path, system = (args.model, args.system) if args.model else (ROOT / "reports/cartpole/model.pt", "cartpole")
        refuted_part(coils.load_model(path, system).double().eval())
    if args.part == "splits":
        path, system = (args.model, args.system) if args.model else (ROOT / "reports/unicycle/model.pt", "unicycle")
        splits_part(coils.load_model(path, system).double().eval())


if __name__ == "__main__":
    main()
