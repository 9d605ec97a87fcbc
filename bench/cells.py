"""Cells of the grid check per second on one process and on a Dask cluster, the cost to certify
against the number of states, and the cells a refuted decrease no longer costs.

    PYTHONPATH=. python bench/cells.py                      # both parts
    PYTHONPATH=. python bench/cells.py --part workers --model reports/cartpole/model.pt --system cartpole
    PYTHONPATH=. python bench/cells.py --part dimensions
    PYTHONPATH=. python bench/cells.py --part refuted       # the bundled cart-pole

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
2. ``dimensions``: for n = 2, 3, 4 the closed form ``LINEAR<n>`` (xdot = A x + e_1 u with
   A + A^T = -2 I) with the all-zero model (V = eps_pd ||x||^2, u* = 0, so Vdot = -2 eps_pd ||x||^2):
   the cells and seconds of the grid check's refinement until its level is within 1% of the
   exact one (eps_pd: the ball inscribed in X), in one process; then what n = 6 would need at
   the measured growth per dimension.
3. ``refuted``: the grid check's refinement of a model whose decrease is refuted below V on the
   excluded ball (default: the bundled cart-pole), as the grid check runs it (its sampled level,
   its cell budget, one process), without a floor of max_B V (the baseline: refinement as before
   the stop) and with :func:`verify.bounds._cells.ball_value_lower` (it stops at the refutation);
   printed: cells, seconds and whether a level is certified, for both.

The load average is printed with every figure: measure on a quiet machine before quoting one.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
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
from verify.bounds._cells import ball_value_lower, certified_region, check_cells, refutation  # noqa: E402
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


LINEAR2, LINEAR3, LINEAR4 = _linear(2), _linear(3), _linear(4)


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


def dimensions_part() -> None:
    rows = []
    for system in (LINEAR2, LINEAR3, LINEAR4):
        model = zero_model(system)
        exact = model.config.eps_pd  # min of V = eps_pd ||x||^2 on the boundary of [-1, 1]^n
        start = time.perf_counter()
        cells = check_cells(model_spec(model), system, 0.05, target_level=exact, max_cells=5_000_000)
        seconds = time.perf_counter() - start
        level = certified_region(cells, 0.05).level
        rows.append((system.state_dim, cells.cells_evaluated, seconds))
        print(f"  n = {system.state_dim}: {cells.cells_evaluated:9d} cells  {seconds:7.1f} s  level {level:.4f} "
              f"({100 * level / exact:.1f}% of the exact {exact})  ({load()})", flush=True)
    growth = (rows[-1][1] / rows[0][1]) ** (1 / (rows[-1][0] - rows[0][0]))
    rate = rows[-1][1] / rows[-1][2]
    need = rows[-1][1] * growth ** 2
    print(f"  growth {growth:.1f}x cells per added state; n = 6 would need about {need:.2e} cells, "
          f"{need / rate / 3600:.1f} h on one worker at n = 4's rate")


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--part", choices=("workers", "dimensions", "refuted", "both"), default="both")
    parser.add_argument("--model", help="a model file (default: the zero model of LINEAR4; for refuted the bundled "
                                        "cart-pole's)")
    parser.add_argument("--system", help="its system (bundled name or path.py:NAME)")
    parser.add_argument("--cells", type=int, default=200_000)
    args = parser.parse_args()
    single_threaded()
    print(f"cores: {os.cpu_count()}; {load()}")
    if args.part in ("workers", "both"):
        model = (coils.load_model(args.model, args.system).double().eval() if args.model
                 else zero_model(coils.get_system(f"{Path(__file__).resolve()}:LINEAR4")))
        workers_part(model, args.cells)
    if args.part in ("dimensions", "both"):
        dimensions_part()
    if args.part == "refuted":
        path, system = (args.model, args.system) if args.model else (ROOT / "reports/cartpole/model.pt", "cartpole")
        refuted_part(coils.load_model(path, system).double().eval())


if __name__ == "__main__":
    main()
