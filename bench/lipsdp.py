"""Lipschitz-bound benchmark: certified LipSDP, clarabel, domain bound, spectral product, samples.

One run, for networks of the paper's shapes -- g_f 3-100-100-2 (and with three hidden layers,
3-100-100-100-2), g_u and g_V 2-50-50-1 -- random and trained. For each network one row:

* ``LipSDP``   -- :func:`verify.bounds._lipsdp.lipsdp_bound` (LipSDP-Neuron, default solver: CVXOPT
  above 40 LMI rows), the *certified* value (Schur complement + Rump 2006 PSD proof) and its
  wall time; ``solver`` is sqrt of the solver's own rho (unverified) and ``gap`` is
  certified / solver - 1;
* ``clarabel`` -- the same plain dense LMI solved by clarabel
  (``lipsdp_bound(spec, solver='CLARABEL')``) in a child process with a wall-clock limit
  (``--clarabel-timeout``, 0 skips it) and an address-space limit; the solver's value and the child's
  seconds (the child's interpreter start is not counted). LMIs over 120 rows are skipped:
  clarabel needed 22 GB on the 203-row LMI (docs/design.md section 6, "LipSDP");
* ``domain``   -- :func:`verify.bounds._domain_lipschitz.domain_lipschitz_bound` on the network's box
  (X x U for g_f, X for g_u, g_V), value, seconds, boxes, converged;
* ``spectral`` -- :func:`verify.bounds._lipsdp.spectral_product_bound`;
* ``sampled``  -- max of ``||J(x)||_2`` (:meth:`MLPSpec.jacobian`) over random points of the box
  and its corners (an estimate, a lower bound of the domain constant); ``dom/LB`` is the domain
  bound over the larger of that and the branch and bound's own sampled maximum.

Then, for each model, L_f* (:func:`verify.bounds._lipschitz.projected_model_lipschitz`,
``VerifySettings()``) beside its sampled estimates (box centres of its partition, and random
points), with wall and CPU seconds. The region is Theorem 2's ``{||x|| >= r - delta} x U`` with
``r`` and ``delta`` from the ``certificate.json`` beside the model; without one,
``0.1 x half-width of X`` stands in for ``r - delta``.

Random networks: weights and biases N(0, 1/fan_in), seeded; tanh hidden layers for g_f, g_u,
smoothed ReLU (d = 0.005) for g_V; boxes of Van der Pol (X = [-1.3, 1.3]^2, U = [-5, 5]).
Trained networks come from the model files (``coils.load_model``, ``model.double()``,
``verify.arithmetic._extract.model_spec``); without ``reports/NAME/model.pt`` quick models are trained into
``/tmp/bench_models`` (10 epochs) and used instead.

Timings on a shared machine are noisy: the load averages are printed at start and end.
BLAS and torch use at most 2 threads.

Usage::

    PYTHONPATH=. python bench/lipsdp.py                # full run
    PYTHONPATH=. python bench/lipsdp.py --quick        # fewer networks, smaller budgets
    PYTHONPATH=. python bench/lipsdp.py --fstar-only   # only the L_f* table
    PYTHONPATH=. python bench/lipsdp.py --models reports/vanderpol/model.pt --clarabel-timeout 60
"""
from __future__ import annotations

import os

_THREADS = 2
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    try:
        _current = int(os.environ.get(_var, _THREADS))
    except ValueError:
        _current = _THREADS
    os.environ[_var] = str(max(1, min(_current, _THREADS)))

import argparse  # noqa: E402
import multiprocessing  # noqa: E402
import queue as queue_module  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import zlib  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # before bench/, whose verify.py would shadow the package

from verify.bounds._lipsdp import LipSDPResult, lipsdp_bound, spectral_product_bound  # noqa: E402
from verify.arithmetic._network import MLPSpec  # noqa: E402

BUNDLED_NAMES = ("vanderpol", "pendulum", "bicycle")
FALLBACK_DIR = Path("/tmp/bench_models")
CLARABEL_MAX_ROWS = 120
CLARABEL_MEMORY_BYTES = 8 * 2**30
VDP_X = (np.array([-1.3, -1.3]), np.array([1.3, 1.3]))
VDP_U = (np.array([-5.0]), np.array([5.0]))


# --- networks ----------------------------------------------------------------------------
@dataclass
class Network:
    name: str
    spec: MLPSpec
    lo: np.ndarray
    hi: np.ndarray
    trained: bool

    @property
    def shape(self) -> str:
        return "-".join(str(d) for d in (self.spec.input_dim,) + self.spec.hidden_widths + (self.spec.output_dim,))

    @property
    def rows(self) -> int:
        return self.spec.input_dim + sum(self.spec.hidden_widths)


def random_spec(sizes: tuple[int, ...], activation: str, rng: np.random.Generator) -> MLPSpec:
    """Weights and biases N(0, 1/fan_in)."""
    weights, biases = [], []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        std = 1.0 / np.sqrt(fan_in)
        weights.append(rng.normal(0.0, std, (fan_out, fan_in)))
        biases.append(rng.normal(0.0, std, fan_out))
    return MLPSpec(tuple(weights), tuple(biases), activation, smooth_relu_width=0.005)


def random_networks(seed: int, quick: bool) -> list[Network]:
    xu = (np.concatenate([VDP_X[0], VDP_U[0]]), np.concatenate([VDP_X[1], VDP_U[1]]))
    table = [
        ("rand g_f", (3, 100, 100, 2), "tanh", xu),
        ("rand g_f3", (3, 100, 100, 100, 2), "tanh", xu),
        ("rand g_u", (2, 50, 50, 1), "tanh", VDP_X),
        ("rand g_V", (2, 50, 50, 1), "smooth_relu", VDP_X),
    ]
    out = []
    for k, (name, sizes, act, box) in enumerate(table):  # seeds by position in the full table
        if quick and k not in (0, 3):
            continue
        rng = np.random.default_rng([seed, k])
        out.append(Network(name, random_spec(sizes, act, rng), box[0].copy(), box[1].copy(), False))
    return out


def resolve_models(paths: list[str] | None) -> list[tuple[str, Path]]:
    """(label, path) of each model; default: reports/NAME/model.pt, else quick models in /tmp."""
    if paths:
        return [((Path(p).parent.name or "model") if Path(p).name == "model.pt" else Path(p).stem, Path(p))
                for p in paths]
    found = [(name, REPO / "reports" / name / "model.pt") for name in BUNDLED_NAMES]
    found = [(n, p) for n, p in found if p.exists()]
    if found:
        print("models: " + ", ".join(str(p.relative_to(REPO)) for _, p in found))
        return found
    print(f"no reports/NAME/model.pt exists: using quick models (10 epochs) in {FALLBACK_DIR}")
    FALLBACK_DIR.mkdir(parents=True, exist_ok=True)
    out = []
    for name in BUNDLED_NAMES:
        path = FALLBACK_DIR / f"{name}.pt"
        stale = _unloadable(path) if path.exists() else None
        if path.exists() and stale is None:
            print(f"  {path} (existing)")
        else:
            if stale is not None:
                print(f"  {path} does not load with this code ({stale}): retraining it")
            cmd = [sys.executable, "-m", "coils.cli", "--system", name, "-o", str(path), "--epochs", "10", "--quiet"]
            print(f"  training {path}: PYTHONPATH=. {' '.join(cmd[1:])}", flush=True)
            env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
            subprocess.run(cmd, check=True, cwd=REPO, env=env, stdout=subprocess.DEVNULL)
        out.append((name, path))
    return out


def _unloadable(path: Path) -> str | None:
    """Why a throwaway model file does not load with the current code, or None."""
    import coils

    try:
        coils.load_model(path)
    except coils.InputError as exc:
        return str(exc)
    return None


def trained_networks(label: str, path: Path):
    """The model's networks with their boxes, the exported ModelSpec and the system."""
    import torch

    import coils
    from verify.arithmetic._extract import model_spec
    from coils.systems import xu_box

    torch.set_num_threads(min(_THREADS, torch.get_num_threads()))
    model = coils.load_model(path)
    model.double()
    spec = model_spec(model)
    system = model.system
    x_lo, x_hi = np.asarray(system.x_lb, float), np.asarray(system.x_ub, float)
    xu_lo, xu_hi = xu_box(system)
    nets = []
    for key, name, box in (("g_f", "g_f", (xu_lo, xu_hi)), ("g_f1", "g_f1", (x_lo, x_hi)),
                           ("g_f2", "g_f2", (x_lo, x_hi)), ("g_u", "g_u", (x_lo, x_hi)),
                           ("g_v", "g_V", (x_lo, x_hi))):
        net = getattr(spec, key)
        if net is not None:
            nets.append(Network(f"{label} {name}", net, np.asarray(box[0], float), np.asarray(box[1], float), True))
    return nets, spec, system


# --- measurements ------------------------------------------------------------------------
def _clarabel_child(spec: MLPSpec, out) -> None:
    try:
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (CLARABEL_MEMORY_BYTES, CLARABEL_MEMORY_BYTES))
    except (ImportError, ValueError, OSError):
        pass
    out.put(lipsdp_bound(spec, solver="CLARABEL"))


def clarabel_run(spec: MLPSpec, timeout: float) -> tuple[LipSDPResult | None, str]:
    """Clarabel on the plain dense LMI in a child process; (result, note)."""
    ctx = multiprocessing.get_context("spawn")
    out = ctx.Queue()
    proc = ctx.Process(target=_clarabel_child, args=(spec, out), daemon=True)
    start = time.perf_counter()
    proc.start()
    try:
        res = out.get(timeout=timeout)
    except queue_module.Empty:
        res = None
    if res is None:
        if proc.is_alive():
            proc.terminate()
        proc.join(5)
        if proc.is_alive():
            proc.kill()
            proc.join()
        if proc.exitcode not in (None, 0) and time.perf_counter() - start < timeout:
            return None, f"crashed (exit {proc.exitcode})"
        return None, f"timeout {timeout:g} s"
    proc.join(5)
    return res, ""


def sampled_max(spec: MLPSpec, lo: np.ndarray, hi: np.ndarray, n: int, rng: np.random.Generator) -> float:
    """Largest ||J(x)||_2 over n uniform points of [lo, hi] and its corners (an estimate)."""
    dim = lo.size
    bits = ((np.arange(2**dim)[:, None] >> np.arange(dim)) & 1).astype(bool)
    corners = np.where(bits, hi, lo)
    pts = np.concatenate([corners, lo + (hi - lo) * rng.random((n, dim))])
    best = 0.0
    for chunk in np.array_split(pts, max(1, len(pts) // 4000)):
        best = max(best, float(np.max(np.linalg.norm(spec.jacobian(chunk), 2, axis=(1, 2)))))
    return best


def measure(net: Network, args, run_clarabel: bool, skip_note: str, rng) -> dict:
    from verify.bounds._domain_lipschitz import domain_lipschitz_bound

    row = {"net": net}
    t = time.perf_counter()
    row["sdp"] = lipsdp_bound(net.spec)
    row["sdp_wall"] = time.perf_counter() - t
    if net.rows > CLARABEL_MAX_ROWS:
        row["clar"], row["clar_note"] = None, "skipped (memory: docs/design.md section 6)"
    elif args.clarabel_timeout <= 0:
        row["clar"], row["clar_note"] = None, "skipped (--clarabel-timeout 0)"
    elif not run_clarabel:
        row["clar"], row["clar_note"] = None, skip_note
    else:
        row["clar"], row["clar_note"] = clarabel_run(net.spec, args.clarabel_timeout)
    row["dom"] = domain_lipschitz_bound(net.spec, net.lo, net.hi, rel_tol=0.02, max_seconds=args.domain_seconds)
    row["spec_prod"] = spectral_product_bound(net.spec).value
    t = time.perf_counter()
    row["sampled"] = sampled_max(net.spec, net.lo, net.hi, args.samples, rng)
    row["sampled_s"] = time.perf_counter() - t
    return row


def fstar_sampled_random(spec, system, inner: float, n: int, rng) -> float:
    """Largest ||J_{f*}|| over n random points of {||x|| >= inner} x U (an estimate)."""
    from verify.bounds import _enclosures as enc
    from coils.systems import xu_box

    lo, hi = xu_box(system)
    k = spec.state_dim
    pts = lo + (hi - lo) * rng.random((4 * n, lo.size))
    pts = pts[np.linalg.norm(pts[:, :k], axis=1) >= inner][:n]
    best = -np.inf
    for chunk in np.array_split(pts, max(1, len(pts) // 1000)):
        z = enc.point_jet(chunk, 2)
        parts = enc.components(z)
        grads = enc.projected(spec, enc.stack(parts[:k]), enc.stack(parts[k:])).grad.mid
        best = max(best, float(np.nanmax(np.linalg.norm(grads, ord=2, axis=(-2, -1)))))
    return best


# --- printing ----------------------------------------------------------------------------
def _f(v, fmt="{:.4g}") -> str:
    return "-" if v is None else fmt.format(v)


HEADER = (f"{'network':<15} {'shape':<17} {'rows':>4} | {'LipSDP':>9} {'s':>6} {'solver':>9} {'gap':>9} | "
          f"{'clarabel':>9} {'s':>6} {'cert/cl-1':>9} | {'domain':>8} {'s':>6} {'boxes':>8} {'conv':>4} | "
          f"{'spectral':>9} | {'sampled':>8} {'dom/LB':>6}")


def format_row(row: dict) -> str:
    net, sdp, dom = row["net"], row["sdp"], row["dom"]
    gap = None
    if sdp.value is not None and sdp.solver_value:
        gap = sdp.value / sdp.solver_value - 1.0
    clar = row["clar"]
    if clar is None:
        clar_part = f"{row['clar_note']:<36}"
    else:
        cl_gap = sdp.value / clar.solver_value - 1.0 if (sdp.value and clar.solver_value) else None
        clar_part = f"{_f(clar.solver_value):>9} {clar.seconds:>6.1f} {_f(cl_gap, '{:+.2e}'):>9}"
        if clar.solver_value is None:
            clar_part = f"{'failed: ' + clar.message[:28]:<36}"
    lb = max(row["sampled"], dom.lower_estimate)
    sdp_value = _f(sdp.value) if sdp.status == "certified" else "inconcl."
    return (f"{net.name:<15} {net.shape:<17} {net.rows:>4} | {sdp_value:>9} {row['sdp_wall']:>6.1f} "
            f"{_f(sdp.solver_value):>9} {_f(gap, '{:+.2e}'):>9} | {clar_part} | "
            f"{dom.upper:>8.4g} {dom.seconds:>6.1f} {dom.boxes:>8d} {'yes' if dom.converged else 'no':>4} | "
            f"{row['spec_prod']:>9.4g} | {row['sampled']:>8.4g} {dom.upper / lb:>6.3f}")


def targets(rows: list[dict]) -> list[str]:
    out = ["targets (per network):"]
    for row in rows:
        net, sdp, dom = row["net"], row["sdp"], row["dom"]
        refs = [v for v in (sdp.solver_value, row["clar"].solver_value if row["clar"] else None) if v]
        ok_sdp = sdp.value is not None and refs and all(sdp.value / r - 1 <= 0.01 for r in refs) and row["sdp_wall"] < 10
        line = (f"  {net.name:<15} LipSDP within 1% of the SDP optimum (solver{'/clarabel' if len(refs) > 1 else ''}) "
                f"in < 10 s: {'met' if ok_sdp else 'MISSED'} ({row['sdp_wall']:.1f} s)")
        if net.trained:
            lb = max(row["sampled"], dom.lower_estimate)
            ok_dom = dom.upper / lb <= 1.05 and dom.seconds < 60
            line += (f"; domain within 5% of sampled in < 60 s: {'met' if ok_dom else 'MISSED'} "
                     f"({dom.upper / lb - 1:+.1%}, {dom.seconds:.1f} s)")
        out.append(line)
    return out


def load_line(when: str) -> str:
    a, b, c = os.getloadavg()
    return (f"load average ({when}): {a:.2f} {b:.2f} {c:.2f} on {os.cpu_count()} CPUs "
            f"-- the machine is shared, timings depend on other jobs")


def network_table(networks, args) -> None:
    """One row per network (LipSDP, clarabel, domain bound, spectral product, samples)."""
    print()
    print(HEADER)
    print("-" * len(HEADER))
    rows = []
    clarabel_done = 0
    for net in networks:
        rng = np.random.default_rng([args.seed, zlib.crc32(net.name.encode())])  # same points in every mode
        run_clar = not (args.quick and clarabel_done >= 1)
        row = measure(net, args, run_clar, "skipped (--quick)", rng)
        if row["clar"] is not None or row["clar_note"].startswith(("timeout", "crashed")):
            clarabel_done += 1
        rows.append(row)
        print(format_row(row), flush=True)
    print()
    print("LipSDP: certified LipSDP-Neuron (verify.bounds._lipsdp, solver "
          f"{', '.join(sorted({r['sdp'].solver for r in rows}))}), s = wall time incl. certification; "
          "solver = sqrt(solver's rho), unverified; gap = certified/solver - 1.")
    print("clarabel: solver value of clarabel on the plain dense LMI (child process, s excludes interpreter "
          "start); cert/cl-1 = certified/clarabel - 1.")
    print("domain: verify.bounds._domain_lipschitz branch and bound on the box (X x U for g_f, X for g_u/g_V; random: "
          "Van der Pol's X = [-1.3,1.3]^2, U = [-5,5]).")
    print(f"sampled: max ||J||_2 over {args.samples} random points and the corners of the box (an estimate); "
          "dom/LB = domain / max(sampled, branch-and-bound box-centre samples).")
    for row in rows:
        for what, res in (("LipSDP", row["sdp"]), ("clarabel", row["clar"])):
            if res is not None and res.status != "certified":
                print(f"  note: {row['net'].name} {what} {res.status}: {res.message}")
    print()
    for line in targets(rows):
        print(line)


def inner_radius(path: Path, system) -> tuple[float, str]:
    """Theorem 2's r - delta from the certificate beside the model, else 0.1 x half-width of X."""
    certificate = path.parent / "certificate.json"
    if certificate.exists():
        import json

        terms = json.loads(certificate.read_text())["checks"]["theorem2"]["terms"]
        return max(terms["r"]["value"] - terms["delta"]["value"], 0.0), "r - delta of certificate.json"
    return 0.1 * system.half_width, "0.1 x half-width of X (no certificate.json)"


def fstar_table(loaded, args) -> None:
    """L_f* of each model (VerifySettings()) beside its sampled estimates, wall and CPU seconds."""
    from verify.bounds._lipschitz import projected_model_lipschitz
    from verify._settings import VerifySettings

    print()
    print("L_f* of the projected model f* on {||x|| >= r - delta} x U, VerifySettings() "
          f"(fstar_max_boxes {VerifySettings().fstar_max_boxes}), deadline {args.fstar_seconds:g} s;")
    print(f"{'model':<12} {'variant':<8} {'inner':>7} | {'L_f*':>9} {'s':>6} {'cpu s':>6} {'boxes':>6} "
          f"{'status':<18} | {'sampled(centres)':>16} {'sampled(random)':>15} {'s':>5} {'L/sampled':>9}  inner radius")
    for label, path, spec, system in loaded:
        inner, source = inner_radius(Path(path), system)
        t, cpu = time.perf_counter(), time.process_time()
        res = projected_model_lipschitz(spec, system, inner, VerifySettings(),
                                        deadline=time.monotonic() + args.fstar_seconds)
        secs, cpu = time.perf_counter() - t, time.process_time() - cpu
        if res.partition is None:
            print(f"{label:<12} {spec.variant:<8} {inner:>7.4g} | {res.bound.method}")
            continue
        part = res.partition
        status = "converged" if part.converged else ("time budget spent" if part.out_of_time else "box budget spent")
        t = time.perf_counter()
        rand = fstar_sampled_random(spec, system, inner, args.samples, np.random.default_rng([args.seed, 2000]))
        rand_s = time.perf_counter() - t
        best = max(v for v in (res.sampled.value, rand) if v is not None)
        ratio = res.bound.value / best if res.bound.value is not None else None
        print(f"{label:<12} {spec.variant:<8} {inner:>7.4g} | {_f(res.bound.value):>9} {secs:>6.1f} {cpu:>6.1f} "
              f"{len(part.lo):>6d} {status:<18} | {_f(res.sampled.value):>16} {rand:>15.4g} {rand_s:>5.1f} "
              f"{_f(ratio, '{:.4g}'):>9}  {source}")
    print(f"sampled(centres): largest Jacobian norm at the partition's box centres; sampled(random): at "
          f"{args.samples} random points of the region; L/sampled against the larger.")
    print()


# --- main --------------------------------------------------------------------------------
def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench/lipsdp.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", help="model files (default: reports/NAME/model.pt that exist)")
    p.add_argument("--quick", action="store_true", help="fewer networks, smaller budgets")
    p.add_argument("--clarabel-timeout", type=float, default=120.0, help="seconds per clarabel solve (default 120; 0 skips clarabel)")
    p.add_argument("--domain-seconds", type=float, help="time budget of each domain bound (default 60, quick 10)")
    p.add_argument("--samples", type=int, help="random points of the sampled bound (default 20000, quick 5000)")
    p.add_argument("--fstar-seconds", type=float, help="time budget of each L_f* bound (default 300, quick 60)")
    p.add_argument("--fstar-only", action="store_true", help="only the L_f* table (skip the network bounds)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    args.domain_seconds = args.domain_seconds or (10.0 if args.quick else 60.0)
    args.samples = args.samples or (5000 if args.quick else 20000)
    args.fstar_seconds = args.fstar_seconds or (60.0 if args.quick else 300.0)

    import torch

    torch.set_num_threads(min(_THREADS, torch.get_num_threads()))
    import cvxpy
    import scipy

    run_start = time.perf_counter()
    print(load_line("start"))
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, scipy {scipy.__version__}, cvxpy "
          f"{cvxpy.__version__}, torch {torch.__version__}; threads: BLAS {os.environ['OPENBLAS_NUM_THREADS']}, "
          f"torch {torch.get_num_threads()}; mode {'quick' if args.quick else 'full'}; seed {args.seed}")
    print(f"budgets: domain {args.domain_seconds:g} s (rel_tol 0.02), samples {args.samples}, "
          f"clarabel timeout {args.clarabel_timeout:g} s (<= {CLARABEL_MAX_ROWS} LMI rows), "
          f"L_f* {args.fstar_seconds:g} s")

    models = resolve_models(args.models)
    if args.quick:
        models = models[:1]
    networks = random_networks(args.seed, args.quick)
    loaded = []
    for label, path in models:
        nets, spec, system = trained_networks(label, path)
        networks += nets
        loaded.append((label, path, spec, system))

    if not args.fstar_only:
        network_table(networks, args)
    fstar_table(loaded, args)
    print(f"total {time.perf_counter() - run_start:.0f} s")
    print(load_line("end"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
