"""Grid-check benchmark: the adaptive, mean-value refined ``verify.bounds._cells.check_cells`` against a
fixed-grid, global-Lipschitz baseline, and the wall time of a whole ``coils-verify`` run.

For each model (``reports/NAME/model.pt``, or paths given on the command line; when neither
exists, quick models are trained with ``coils-train --epochs 5 --n-samples 20000`` into a
temporary folder), both methods certify a sublevel set {V <= c} of the TRUE closed loop
``xdot = f(x, u*(x))`` outside the excluded ball (radius ``excluded_fraction`` x half-width of X,
as in ``grid_check``):

* ``adaptive`` -- ``verify.bounds._cells.check_cells``: interval jets of V and of Vdot = gradV^T f over
  each cell, mean-value refined, unproven cells split in four, steered by the sampled level.
* ``baseline`` -- a uniform k x k grid of cell centres; V and Vdot at the centres in float64
  (torch), and per-cell bounds ``V(c) +- L_V h`` and ``Vdot(c) + L_Vdot h`` with h the cell's
  half-diagonal. ``L_V = sup_X ||gradV||`` and
  ``L_Vdot = sup_X ||Hess V|| sup_X ||F|| + sup_X ||J_F|| sup_X ||gradV||`` (F the closed loop,
  J_F its Jacobian; spectral norms bounded by Frobenius norms of the interval magnitudes) come
  from ``verify.bounds._enclosures`` on ONE box, all of X: a sound but crude global Lipschitz bound of
  Vdot (the product rule of grad(gradV . F) = Hess V F + J_F^T gradV). The grid doubles
  (k = initial, 2 initial, ...) until its level reaches the adaptive level or the cell budget
  is spent. (Centre values are float64 evaluations, not rigorous enclosures; the bench only
  compares effort, the certificate uses the adaptive check.)

Besides the trained models, the closed-form cases of the tests (tests/verify/grid_fixtures.py:
xdot = -x, a stabilised saddle, a bump, a random cubic; V = eps_pd ||x||^2 up to a small random
g_V) are benchmarked too (``--no-synthetic`` skips them): quick-trained models often certify
nothing, and these have a known region.

Printed per model and method: cells evaluated, wall seconds, CPU seconds, cells per wall
second, certified level c (None when nothing is certified), the certified area fraction
(estimate: share of a 401^2 grid of X in the component of {V <= c} at the origin, as
``grid_check`` reports it) and its sound lower bound (area of cells with V <= c throughout).
Then the wall time of the whole ``coils-verify MODEL`` (every check) for one model, with the
load averages (os.getloadavg) before and after, in one process (``--workers 1``) and on a local
Dask cluster of two workers (``--workers 2``; each process single-threaded, since the small
batched operations run many times slower with two torch threads on a loaded 2-core machine).

Usage::

    PYTHONPATH=. python bench/grid.py                       # reports/*/model.pt, or quick models
    PYTHONPATH=. python bench/grid.py path/to/model.pt ...  # given models
    PYTHONPATH=. python bench/grid.py --no-verify --baseline-max-cells 1000000

Timings on a shared machine are noisy: read them with the load averages printed beside them.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from coils.checkpoint import load_checkpoint  # noqa: E402
from verify.bounds import _enclosures as enc  # noqa: E402
from verify.arithmetic._extract import model_spec  # noqa: E402
from verify.bounds._cells import DECREASE, EXCLUDED, FAIL, UNKNOWN, GridCells, certified_region, check_cells  # noqa: E402
from verify.checks._grid import region_mask, sampled_level, true_decrease_samples  # noqa: E402
from verify.arithmetic._partition import grid_boxes  # noqa: E402
from verify._settings import VerifySettings  # noqa: E402

BUNDLED = ("vanderpol", "pendulum", "bicycle")


@dataclass
class Row:
    model: str
    method: str
    cells: int
    seconds: float
    cpu: float
    level: float | None
    area: float
    area_lower: float
    note: str = ""


def load(text: str) -> str:
    one, five, fifteen = os.getloadavg()
    return f"{text} load {one:.2f} {five:.2f} {fifteen:.2f}"


# --- models --------------------------------------------------------------------------------------
def _command(module: str, script: str) -> list[str]:
    found = shutil.which(script)
    return [found] if found else [sys.executable, "-m", module]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def find_models(paths: list[str], train_dir: Path, epochs: int, n_samples: int) -> list[Path]:
    if paths:
        return [Path(p) for p in paths]
    bundled = sorted((REPO / "reports").glob("*/model.pt"))
    if bundled:
        return bundled
    models = []
    for name in BUNDLED:
        out = train_dir / name / "model.pt"
        if not out.exists():
            out.parent.mkdir(parents=True, exist_ok=True)
            print(f"training a quick {name} model into {out} ...", file=sys.stderr, flush=True)
            subprocess.run(_command("coils.cli", "coils-train") + [
                "--system", name, "--epochs", str(epochs), "--n-samples", str(n_samples), "-o", str(out),
                "--quiet"], check=True, env=_env(), stdout=subprocess.DEVNULL)
        models.append(out)
    return models


# --- the baseline ----------------------------------------------------------------------------------
def _frobenius_mag(interval) -> float:
    return float(np.sqrt((interval.mag() ** 2).sum()))


def global_lipschitz(spec, system) -> tuple[float, float]:
    """Sound upper bounds of sup_X ||gradV|| (L_V) and of the Lipschitz constant of Vdot on X
    (L_Vdot), from interval jets over the single box X."""
    lo, hi = np.asarray(system.x_lb, float)[None], np.asarray(system.x_ub, float)[None]
    n = spec.state_dim
    x2 = enc.variables(lo, hi, 2)
    gradient = enc.gradient(enc.lyapunov(spec, x2), n)          # val: gradV, grad: Hess V
    x1 = enc.first_order(x2)
    closed = enc.true_dynamics(system, x1, enc.controller(spec, x1))  # val: F, grad: J_F
    sup_grad = _frobenius_mag(gradient.val)
    sup_hess = _frobenius_mag(gradient.grad)
    sup_f = _frobenius_mag(closed.val)
    sup_jac = _frobenius_mag(closed.grad)
    grow = 1 + 1e-12  # cover the rounding of the few float64 operations above
    return sup_grad * grow, (sup_hess * sup_f + sup_jac * sup_grad) * grow**3


def _inside_ball(lo, hi, radius):
    far = np.maximum(np.abs(lo), np.abs(hi))
    return np.sqrt((far**2).sum(1)) * (1 + 1e-12) < radius


def baseline_round(model64, system, k: int, l_v: float, l_vdot: float, radius: float,
                   chunk: int = 262_144) -> GridCells:
    x_lb, x_ub = np.asarray(system.x_lb, float), np.asarray(system.x_ub, float)
    lo, hi = grid_boxes(x_lb, x_ub, k)
    centres = 0.5 * (lo + hi)
    half_diagonal = 0.5 * float(np.linalg.norm((x_ub - x_lb) / k))
    values, vdots = zip(*(true_decrease_samples(model64, system, centres[i:i + chunk])
                          for i in range(0, len(centres), chunk)))
    v, vdot = np.concatenate(values), np.concatenate(vdots)
    v_lo, v_hi = v - l_v * half_diagonal, v + l_v * half_diagonal
    vdot_hi = vdot + l_vdot * half_diagonal
    outside = np.linalg.norm(centres, axis=1) > radius
    state = np.where(vdot_hi < 0, DECREASE, np.where((vdot >= 0) & outside, FAIL, UNKNOWN))
    state = np.where(_inside_ball(lo, hi, radius), EXCLUDED, state)
    boundary = np.any((lo <= x_lb) | (hi >= x_ub), axis=1)
    return GridCells(lo, hi, v_lo, v_hi, vdot_hi, state, boundary, False, len(lo))


def certified(region) -> float | None:
    return region.level if np.isfinite(region.level) and region.level > region.inner_level else None


def area_estimate(model64, system, level: float | None) -> float:
    if level is None:
        return 0.0
    _, inside = region_mask(model64, system, level, 401)
    return float(inside.mean())


def synthetic_cases() -> list[tuple[str, object, object]]:
    """The closed-form systems and hand-set models of the tests (tests/verify/grid_fixtures.py),
    whose certified region is known: decay (c -> eps_pd), saddle, bump, cubic."""
    sys.path.insert(0, str(REPO / "tests" / "verify"))
    import grid_fixtures as fx

    saddle = fx.saddle_system()
    cubic = fx.random_cubic_system(5)
    bump = fx.bump_system((0.5, 0.0), 0.02)
    decay = fx.linear_system(1.0)
    return [("decay (closed form)", fx.zero_model(decay), decay),
            ("saddle (closed form)", fx.stabilising_model(saddle), saddle),
            ("bump (closed form)", fx.zero_model(bump), bump),
            ("cubic5 (closed form)", fx.random_model(cubic, 5), cubic)]


def bench_model(path: Path, args, settings: VerifySettings) -> tuple[list[Row], str]:
    checkpoint = load_checkpoint(path)
    model64 = copy.deepcopy(checkpoint.model).double()
    system = model64.system
    name = f"{system.name} ({path.parent.name})" if path.parent.name != system.name else system.name
    return bench_case(name, model64, system, args, settings)


def bench_case(name: str, model64, system, args, settings: VerifySettings) -> tuple[list[Row], str]:
    spec = model_spec(model64)
    radius = settings.excluded_fraction * system.half_width
    x_area = float(np.prod(np.subtract(system.x_ub, system.x_lb)))
    target = sampled_level(model64, system, radius)

    wall, cpu = time.perf_counter(), time.process_time()
    cells = check_cells(spec, system, radius, target_level=target, initial=args.initial, max_cells=args.max_cells)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    region = certified_region(cells, radius)
    level = certified(region)
    rows = [Row(name, "adaptive", cells.cells_evaluated, wall, cpu, level, area_estimate(model64, system, level),
                region.area_lower / x_area if level is not None else 0.0, f"limited by {region.limiting}")]

    wall, cpu = time.perf_counter(), time.process_time()
    l_v, l_vdot = global_lipschitz(spec, system)
    evaluated, k, base_level, base_region, proven = 0, args.initial, None, None, 0.0
    while evaluated + k**system.state_dim <= args.baseline_max_cells:
        grid = baseline_round(model64, system, k, l_v, l_vdot, radius)
        evaluated += grid.cells_evaluated
        base_region = certified_region(grid, radius)
        base_level = certified(base_region)
        checked = grid.state != EXCLUDED
        proven = float((grid.state[checked] == DECREASE).mean())
        if base_level is not None and level is not None and base_level >= level:
            break
        k *= 2
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    reached = base_level is not None and level is not None and base_level >= level
    last_k = k if reached else k // 2
    note = (f"grid {last_k}^{system.state_dim} ({100 * proven:.0f}% of cells proven), L_V {l_v:.3g}, "
            f"L_Vdot {l_vdot:.3g}; "
            + ("reached the adaptive level" if reached else "cell budget spent"))
    rows.append(Row(name, "baseline", evaluated, wall, cpu, base_level, area_estimate(model64, system, base_level),
                    base_region.area_lower / x_area if base_level is not None and base_region else 0.0, note))
    return rows, f"{name}: sampled level {target:.4g}, excluded radius {radius:.3g}"


def _fmt(value, spec):
    return "None" if value is None else format(value, spec)


def print_table(rows: list[Row]) -> None:
    head = (f"{'model':<24} {'method':<9} {'cells':>9} {'wall s':>8} {'cpu s':>8} {'cells/s':>9} "
            f"{'level c':>10} {'area':>6} {'area lb':>7}  note")
    print(head)
    print("-" * len(head))
    for r in rows:
        rate = r.cells / r.seconds if r.seconds > 0 else float("inf")
        print(f"{r.model:<24} {r.method:<9} {r.cells:>9d} {r.seconds:>8.2f} {r.cpu:>8.2f} {rate:>9.0f} "
              f"{_fmt(r.level, '10.4g'):>10} {r.area:>6.3f} {r.area_lower:>7.3f}  {r.note}")


def time_verify(path: Path, time_budget: float, workers: int) -> str:
    """Wall time of ``coils-verify PATH`` with every check and ``--workers`` ``workers``."""
    out = Path(tempfile.mkdtemp(prefix="bench-grid-")) / "certificate.json"
    command = _command("verify.commands._verify", "coils-verify") + [str(path), "--json", str(out), "--quiet", "--time-budget",
                                                        str(time_budget), "--workers", str(workers)]
    before = os.getloadavg()
    start = time.perf_counter()
    done = subprocess.run(command, env=_env(), capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = os.getloadavg()
    lines = [f"coils-verify {path} (every check, --workers {workers}): {wall:.1f} s wall, "
             f"exit code {done.returncode}",
             f"  load average (1, 5, 15 min) before {before[0]:.2f} {before[1]:.2f} {before[2]:.2f}, "
             f"after {after[0]:.2f} {after[1]:.2f} {after[2]:.2f}; {os.cpu_count()} CPUs"]
    if out.exists():
        certificate = json.loads(out.read_text())
        timings = certificate.get("timings", {})
        checks = certificate.get("checks", {})
        per_check = ", ".join(f"{k} {v:.1f} s" for k, v in timings.items() if isinstance(v, (int, float)))
        lines.append(f"  certificate timings: {per_check}")
        lines.append("  statuses: " + ", ".join(f"{k} {v['status']}" for k, v in checks.items()))
    elif done.stderr:
        lines.append("  stderr: " + done.stderr.strip().splitlines()[-1])
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    defaults = VerifySettings()
    p = argparse.ArgumentParser(prog="bench/grid.py", description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="*", help="model files (default reports/*/model.pt, else quick models)")
    p.add_argument("--initial", type=int, default=32, help="initial cells per axis of both methods (default 32)")
    p.add_argument("--max-cells", type=int, default=defaults.grid_max_cells,
                   help=f"cell budget of the adaptive check (default {defaults.grid_max_cells})")
    p.add_argument("--baseline-max-cells", type=int, default=4 * 1024**2,
                   help="total cells the baseline may evaluate over its doubling rounds (default 4194304)")
    p.add_argument("--train-dir", default=str(Path(tempfile.gettempdir()) / "coils-bench-grid"),
                   help="where quick models are trained when no model is found")
    p.add_argument("--epochs", type=int, default=5)
    p.add_argument("--n-samples", type=int, default=20_000)
    p.add_argument("--verify-model", help="model to time coils-verify on (default: the first model)")
    p.add_argument("--no-verify", action="store_true", help="skip timing coils-verify")
    p.add_argument("--verify-workers", choices=("1", "2", "both"), default="both",
                   help="time coils-verify with --workers 1, 2 or both, side by side (default both)")
    p.add_argument("--time-budget", type=float, default=defaults.time_budget, help="coils-verify --time-budget")
    p.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's choice)")
    p.add_argument("--no-synthetic", action="store_true",
                   help="skip the closed-form cases of tests/verify/grid_fixtures.py (known regions)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    models = find_models(args.models, Path(args.train_dir), args.epochs, args.n_samples)
    print(load(f"grid benchmark, torch threads {torch.get_num_threads()}, {os.cpu_count()} CPUs;"))
    rows, notes = [], []
    for path in models:
        model_rows, note = bench_model(path, args, defaults)
        rows += model_rows
        notes.append(note)
        print(load(f"  done {path}"), file=sys.stderr, flush=True)
    for name, model64, system in ([] if args.no_synthetic else synthetic_cases()):
        model_rows, note = bench_case(name, model64, system, args, defaults)
        rows += model_rows
        notes.append(note)
        print(load(f"  done {name}"), file=sys.stderr, flush=True)
    print_table(rows)
    for note in notes:
        print(note)
    print(load("after the table:"))
    if not args.no_verify:
        target = Path(args.verify_model) if args.verify_model else models[0]
        for workers in {"1": [1], "2": [2], "both": [1, 2]}[args.verify_workers]:
            print(time_verify(target, args.time_budget, workers), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
