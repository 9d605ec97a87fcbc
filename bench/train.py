"""Training benchmark: throughput and wall time to a validation residual target.

Prints one table comparing, in the same process and on the same data:

* ``coils``    -- the library: ``CoILSModel`` (gradV computed in the forward pass by g_V's
  reverse sweep written out as tensor operations) trained by ``coils.train.fit`` with the ``TrainConfig()`` defaults;
* ``baseline`` -- the straightforward implementation: the same model, but V by a plain forward
  pass of g_V and gradV by ``torch.autograd.grad(V.sum(), x, create_graph=True)`` (a double
  backward through the projection), trained by the same loop with batch 1000, a constant
  Adam learning rate 1e-3, the library's gradient clipping, and none of coils.train's warm
  start, g_V learning-rate ramp or liveness term, until it reaches the target or runs out of
  its time budget.

Measured per run: training wall time (the per-epoch validation that detects the target is
excluded from the clock; the warm start of coils.train is included, and also shown alone),
throughput in training samples per second of the epochs, the time and epoch at
which the validation p99 of ``||xdot - f*(x, u)||`` first reaches the target (default 0.05),
the final validation mean / p99 / max, and (optionally) ``coils.convergence_fraction``.
A second table measures step throughput at equal batch sizes of the library (compiled and
eager), the baseline, and the baseline's step with gradV's cost removed (``FreeGradientModel``,
the most any gradV method could save), interleaving them so that load from other processes hits
all alike (median over rounds), and the share of the compiled step spent in matrix products
(``torch.profiler``), which bounds what fusing or removing everything else could gain.

``--part systems`` instead prints, per system, what the recipe achieves: n, m, training seconds
(the defaults, ``coils.train.train``), the spectral abscissa of the true closed loop's
linearization at the origin, the share of 1000 simulated starts that converge and, with
``--verify``, coils-verify's claim, its certified share of X (a lower bound) and its wall time,
with the baseline beside it where the recipe differs from it: the same training without the
local LQR (``TrainConfig(local_lqr="off")``).

Timings on a shared machine are noisy: compare rows of one run, and read the load averages
printed with the table.

Usage::

    PYTHONPATH=. python bench/train.py                    # vanderpol, coils vs baseline
    PYTHONPATH=. python bench/train.py --quick            # smoke run, seconds
    PYTHONPATH=. python bench/train.py --system pendulum bicycle --no-baseline
    PYTHONPATH=. python bench/train.py --part systems --system cartpole quadrotor --verify
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

import torch

import coils
from coils.config import ModelConfig, TrainConfig
from coils.data import Dataset
from coils.model import V_OUTPUT_SCALE, CoILSModel
from coils.networks import smooth_relu
from coils.train import fit, residual_metrics

_train_module = importlib.import_module("coils.train")  # the name coils.train is the function


class AutogradGradModel(CoILSModel):
    """The CoILS model with gradV by reverse-mode autograd (the straightforward baseline).

    ``V(x) = sigma(g_V(x) - g_V(0)) + eps_pd ||x||^2`` by a plain forward pass of the library's
    ``g_V`` and smoothed ReLU; ``gradV = autograd.grad(V.sum(), x, create_graph=True)``, so the
    loss's backward pass differentiates through a backward pass (double backward).
    Everything else (controller, nominal model, projection, loss) is the library's.
    """

    def _lyapunov_terms(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c = self.config
        training = torch.is_grad_enabled()
        with torch.enable_grad():
            x_in = x if x.requires_grad else x.detach().requires_grad_(True)
            g = V_OUTPUT_SCALE * torch.tanh(self.g_v(x_in)[:, 0])
            g0 = V_OUTPUT_SCALE * torch.tanh(self.g_v(torch.zeros_like(x[:1]))[:, 0])
            value = smooth_relu(g - g0, c.d) + c.eps_pd * (x_in * x_in).sum(-1)
            (grad,) = torch.autograd.grad(value.sum(), x_in, create_graph=training)
        if not training:
            value, grad, g, g0 = value.detach(), grad.detach(), g.detach(), g0.detach()
        return g - g0, value, grad


class FreeGradientModel(CoILSModel):
    """Not a model: the step with the cost of gradV removed, to bound what any gradV method can save.

    V by one plain forward pass of g_V on the batch and the origin together (as the library
    evaluates it), gradV the constant-plus-linear ``2 eps_pd x + 0.1`` (no derivative of g_V at
    all); everything else is the library's. Its samples/s over the baseline's is the largest
    throughput ratio that computing gradV in any other way could give in eager mode.
    """

    def _lyapunov_terms(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c = self.config
        g = V_OUTPUT_SCALE * torch.tanh(self.g_v(torch.cat([x, x.new_zeros((1, x.shape[1]))]))[:, 0])
        s = g[:-1] - g[-1]
        return s, smooth_relu(s, c.d) + c.eps_pd * (x * x).sum(-1), 2 * c.eps_pd * x + 0.1


BASELINE_CONFIG = dict(batch_size=1000, lr=1e-3, lr_final=1e-3, grad_clip=1.0, warm_start_steps=0,
                       v_warmup_steps=0, v_live_weight=0.0, compile=False)  # a double backward cannot be compiled


class _Stop(Exception):
    """Raised from the progress hook to end a run early (target reached or budget spent)."""


@dataclass
class RunResult:
    name: str
    gradient: str
    config: TrainConfig
    epochs: int = 0
    seconds: float = 0.0
    samples: int = 0
    first_epoch: int | None = None
    first_seconds: float | None = None
    warm_seconds: float = 0.0
    compile_seconds: float = 0.0
    compiled: bool = False
    best_p99: float = float("inf")
    final: dict | None = None
    convergence: float | None = None

    @property
    def throughput(self) -> float:
        """Training samples per second of the epochs of eq. (11) (warm start and compilation
        excluded; both are in ``seconds`` and shown on their own)."""
        loop = self.seconds - self.warm_seconds - self.compile_seconds
        return self.samples / loop if loop > 0 else float("nan")


def timed_run(name: str, gradient: str, model_class: type, system: coils.System, train: Dataset,
              validation: Dataset, model_config: ModelConfig, config: TrainConfig, target: float,
              budget: float | None, stop_at_target: bool) -> tuple[RunResult, CoILSModel]:
    """Seeded initialisation as ``coils.train.train``, then ``coils.train.fit`` with a hook that
    measures validation p99 after every epoch with the clock paused."""
    torch.manual_seed(config.seed)
    model = model_class(system, model_config)
    result = RunResult(name, gradient, config)
    last = [time.perf_counter()]

    def progress(epoch: int, epochs: int, loss: float) -> None:
        result.seconds += time.perf_counter() - last[0]
        result.epochs, result.samples = epoch, epoch * len(train)
        p99 = residual_metrics(model, validation)["residual_p99"]
        result.best_p99 = min(result.best_p99, p99)
        if result.first_epoch is None and p99 <= target:
            result.first_epoch, result.first_seconds = epoch, result.seconds
            if stop_at_target:
                raise _Stop
        if budget is not None and result.seconds >= budget:
            raise _Stop
        last[0] = time.perf_counter()

    library_warm_start, library_objective = _train_module.warm_start, _train_module.TrainObjective

    def timed_warm_start(*args, **kwargs):
        start = time.perf_counter()
        try:
            return library_warm_start(*args, **kwargs)
        finally:
            result.warm_seconds += time.perf_counter() - start

    class TimedObjective(library_objective):
        """The library's objective; its construction (compilation and probe step) is timed."""

        def __init__(self, *args, **kwargs):
            start = time.perf_counter()
            super().__init__(*args, **kwargs)
            result.compile_seconds += time.perf_counter() - start
            result.compiled = self.compiled

    model.train()
    _train_module.warm_start, _train_module.TrainObjective = timed_warm_start, TimedObjective
    try:
        fit(model, train, config, progress)
    except _Stop:
        pass
    finally:
        _train_module.warm_start, _train_module.TrainObjective = library_warm_start, library_objective
    model.eval()
    result.final = residual_metrics(model, validation)
    return result, model


MODEL_CLASSES = {"coils": CoILSModel, "baseline": AutogradGradModel, "free": FreeGradientModel}


def _step_rate(spec: dict) -> float:
    """Median samples/s of epochs 2-3 of ``fit`` (warm start off; epoch 1 absorbs compilation)
    for one variant ``spec``, on the first ``spec["samples"]`` training samples."""
    system = coils.get_system(spec["system"])
    train, _ = coils.sample_dataset(system, spec["n_samples"], spec["seed"]).split(
        TrainConfig().val_fraction, spec["seed"])
    subset = Dataset(train.x[:spec["samples"]], train.u[:spec["samples"]], train.xdot[:spec["samples"]])
    _train_module.TRAIN_THREADS, _train_module.COMPILE_MIN_STEPS = spec["threads"], 1
    torch.manual_seed(spec["seed"])
    model = MODEL_CLASSES[spec["label"]](system, ModelConfig())
    config = TrainConfig(epochs=3, batch_size=spec["batch"], seed=spec["seed"], warm_start_steps=0,
                         compile=spec["compiled"])
    ends = []
    fitted = fit(model, subset, config, lambda *_: ends.append(time.perf_counter()))
    if fitted.compiled != spec["compiled"]:
        raise RuntimeError(f"{spec['label']}: torch.compile failed, see the warning above")
    return statistics.median(len(subset) / (b - a) for a, b in zip(ends, ends[1:]))


def step_throughput(system: str, n_samples: int, variants: list[tuple[str, int, int, bool]],
                    rounds: int, samples: int, seed: int) -> dict:
    """Median over ``rounds`` of :func:`_step_rate` for each variant ``(label, batch, threads,
    compiled)``. Every measurement runs in a fresh process of its own, as ``coils-train`` does
    (sharing one process, a run's speed depended on what ran before it in that process, by up
    to 1.5x), and the variants alternate round by round so that outside load hits all alike."""
    rates: dict = {}
    for _ in range(rounds):
        for label, batch, threads, compiled in variants:
            spec = dict(system=system, n_samples=n_samples, seed=seed, samples=samples, label=label,
                        batch=batch, threads=threads, compiled=compiled)
            done = subprocess.run([sys.executable, __file__, "--step-worker", json.dumps(spec)],
                                  check=True, capture_output=True, text=True)
            rates.setdefault((label, batch, threads, compiled), []).append(
                float(done.stdout.strip().splitlines()[-1]))
    return {key: statistics.median(values) for key, values in rates.items()}


MATRIX_PRODUCTS = ("aten::mm", "aten::addmm", "aten::bmm")


def matrix_product_share(system: coils.System, train: Dataset, model_config: ModelConfig, batch: int,
                         seed: int) -> float:
    """Share of the CPU time of ``fit``'s second epoch (compiled, one thread, no warm start) spent
    in matrix products, by ``torch.profiler`` (an estimate: the profiler's own overhead falls
    mostly on the many small operations). ``1 / share`` bounds the speed-up that making every
    other operation free could give."""
    profiler = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])

    def progress(epoch: int, epochs: int, loss: float) -> None:
        (profiler.start if epoch == 1 else profiler.stop)()

    defaults = _train_module.TRAIN_THREADS, _train_module.COMPILE_MIN_STEPS
    _train_module.TRAIN_THREADS, _train_module.COMPILE_MIN_STEPS = 1, 1
    try:
        torch.manual_seed(seed)
        fit(CoILSModel(system, model_config), train,
            TrainConfig(epochs=2, batch_size=batch, seed=seed, warm_start_steps=0), progress)
    finally:
        _train_module.TRAIN_THREADS, _train_module.COMPILE_MIN_STEPS = defaults
    events = profiler.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    return sum(e.self_cpu_time_total for e in events if e.key in MATRIX_PRODUCTS) / total


def _load() -> str:
    try:
        return "/".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "n/a"


def _schedule(config: TrainConfig) -> str:
    if config.lr_final == config.lr:
        return f"{config.lr:g} const"
    return f"{config.lr:g} cos {config.lr_final:g}"


def _fmt(value, spec: str, missing: str = "-") -> str:
    return missing if value is None else format(value, spec)


def print_table(rows: list[RunResult], target: float, header: str) -> None:
    print(header)
    columns = ("run", "gradV", "batch", "lr", "epochs", "train s", "warm s", "compile s", "samples/s",
               f"p99<={target:g} at", "val mean", "val p99", "val max", "conv")
    widths = (8, 12, 5, 15, 6, 7, 6, 9, 9, 16, 8, 8, 8, 5)
    line = lambda cells: "  ".join(str(c).rjust(w) if i else str(c).ljust(w)
                                   for i, (c, w) in enumerate(zip(cells, widths)))
    print(line(columns))
    for r in rows:
        reached = (f"{r.first_seconds:.1f} s (ep {r.first_epoch})" if r.first_epoch is not None
                   else f"no (best {r.best_p99:.3f})")
        print(line((r.name, r.gradient, r.config.batch_size, _schedule(r.config), r.epochs,
                    f"{r.seconds:.1f}", f"{r.warm_seconds:.1f}",
                    f"{r.compile_seconds:.1f}" if r.compiled else "eager", f"{r.throughput:,.0f}", reached,
                    f"{r.final['residual_mean']:.4f}", f"{r.final['residual_p99']:.4f}",
                    f"{r.final['residual_max']:.4f}", _fmt(r.convergence, ".3f"))))


def _verified(model: str, system: str) -> tuple[str, str, float]:
    """coils-verify's claim, certified share of X (lower bound, rounded down) and wall seconds."""
    with tempfile.TemporaryDirectory() as folder:
        certificate = os.path.join(folder, "certificate.json")
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "verify.commands._verify", model, "--system", system, "--json",
                        certificate, "--quiet"], stdout=subprocess.DEVNULL, check=False)
        seconds = time.perf_counter() - start
        with open(certificate) as file:
            claim = json.load(file)["claim"]
    share = claim.get("area_fraction_lower")
    return claim["level"], "-" if share is None else f"{math.floor(1000 * share) / 10:.1f}%", seconds


def systems_table(names: list[str], seed: int, verify: bool) -> None:
    """The ``--part systems`` table (module docstring)."""
    from coils.checkpoint import save_checkpoint
    from coils.train import train, uses_local_lqr

    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, load average (1/5/15 min) at start {_load()}")
    print(f"{'system':<10} {'recipe':<9} {'n':>2} {'m':>2} {'train s':>8} {'abscissa':>9} {'converge':>9}"
          + (f" {'claim':>11} {'share':>7} {'verify s':>9}" if verify else ""))
    for name in names:
        system = coils.get_system(name)
        data = coils.sample_dataset(system, TrainConfig().n_samples, seed)
        recipes = [("defaults", TrainConfig(seed=seed))]
        if uses_local_lqr(CoILSModel(system, ModelConfig()), TrainConfig()):
            recipes.append(("no LQR", TrainConfig(seed=seed, local_lqr="off")))
        for label, config in recipes:
            start = time.perf_counter()
            result = train(system, data, ModelConfig(), config)
            seconds = time.perf_counter() - start
            row = (f"{name:<10} {label:<9} {system.state_dim:>2} {system.control_dim:>2} {seconds:>8.0f} "
                   f"{_fmt(result.metrics['linearization']['true'], '+9.3f'):>9} "
                   f"{100 * coils.convergence_fraction(system, result.model, seed=seed):>8.1f}%")
            if verify:
                with tempfile.TemporaryDirectory() as folder:
                    model = os.path.join(folder, "model.pt")
                    save_checkpoint(model, result.model, train_config=config, metrics=result.metrics,
                                    dataset={"kind": "sampled", "seed": seed, "n": len(data), "digest": data.digest})
                    level, share, verify_seconds = _verified(model, name)
                row += f" {level:>11} {share:>7} {verify_seconds:>9.0f}"
            print(row + f"   (load {_load()})", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--part", choices=("throughput", "systems"), default="throughput",
                   help="throughput: coils vs the autograd baseline (default); systems: the recipe per system")
    p.add_argument("--verify", action="store_true", help="--part systems: also run coils-verify on each model")
    p.add_argument("--system", nargs="+", default=["vanderpol"], help="systems (default vanderpol)")
    p.add_argument("--n-samples", type=int, default=100_000, help="dataset size N (default 1e5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--target", type=float, default=0.05, help="validation p99 target (default 0.05)")
    p.add_argument("--epochs", type=int, help="override TrainConfig().epochs for the coils run")
    p.add_argument("--budget", type=float, default=300.0,
                   help="training seconds the baseline may spend to reach the target (default 300)")
    p.add_argument("--no-baseline", action="store_true", help="only the coils run")
    p.add_argument("--no-convergence", action="store_true", help="skip coils.convergence_fraction")
    p.add_argument("--throughput-rounds", type=int, default=7,
                   help="rounds of the equal-batch throughput table (0 skips it; default 7)")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: N = 1e4, 2 epochs, baseline budget 10 s, 1 throughput round")
    p.add_argument("--step-worker", metavar="SPEC", help=argparse.SUPPRESS)  # one step_throughput run
    args = p.parse_args(argv)
    if args.step_worker:
        print(_step_rate(json.loads(args.step_worker)))
        return 0
    if args.part == "systems":
        systems_table(args.system, args.seed, args.verify)
        return 0
    if args.quick:
        args.n_samples, args.epochs, args.budget = 10_000, 2, 10.0
        args.throughput_rounds, args.no_convergence = 1, True

    defaults = TrainConfig()
    ours = TrainConfig(**{**dataclasses.asdict(defaults), "seed": args.seed, "n_samples": args.n_samples,
                          **({"epochs": args.epochs} if args.epochs is not None else {})})
    baseline = TrainConfig(**{**dataclasses.asdict(ours), **BASELINE_CONFIG, "epochs": 100_000})
    model_config = ModelConfig()
    print(f"torch {torch.__version__}, python {platform.python_version()}, "
          f"{os.cpu_count()} CPUs, load average (1/5/15 min) at start {_load()}")
    for name in args.system:
        system = coils.get_system(name)
        data = coils.sample_dataset(system, args.n_samples, args.seed)
        train, validation = data.split(ours.val_fraction, ours.seed)
        rows = []
        result, model = timed_run("coils", "forward pass", CoILSModel, system, train, validation,
                                  model_config, ours, args.target, None, stop_at_target=False)
        if not args.no_convergence:
            result.convergence = coils.convergence_fraction(system, model, seed=args.seed)
        rows.append(result)
        if not args.no_baseline:
            result, model = timed_run("baseline", "autograd 2x", AutogradGradModel, system, train,
                                      validation, model_config, baseline, args.target, args.budget,
                                      stop_at_target=True)
            if not args.no_convergence:
                result.convergence = coils.convergence_fraction(system, model, seed=args.seed)
            rows.append(result)
        print()
        print_table(rows, args.target,
                    f"{name}: N = {len(data)} ({len(train)} train / {len(validation)} validation), "
                    f"seed {args.seed}, training threads {_train_module.TRAIN_THREADS}, "
                    f"load average now {_load()}")
        if len(rows) == 2:
            speed = rows[0].throughput / rows[1].throughput
            print(f"throughput ratio coils/baseline (each at its own batch): {speed:.2f}x")
            if rows[0].first_seconds is not None and rows[1].first_seconds is not None:
                print(f"time-to-target ratio baseline/coils: "
                      f"{rows[1].first_seconds / rows[0].first_seconds:.2f}x")
        if args.throughput_rounds > 0 and not args.no_baseline:
            threads = _train_module.TRAIN_THREADS
            batches = sorted({1000, ours.batch_size})
            variants = [(label, batch, threads, compiled) for batch in batches
                        for label, compiled in (("coils", True), ("coils", False), ("baseline", False),
                                                ("free", False))]
            variants += [("coils", ours.batch_size, 2, True)] if threads != 2 else []
            samples = min(len(train), 30_000)
            rates = step_throughput(name, args.n_samples, variants, args.throughput_rounds, samples,
                                    args.seed)
            print(f"\nstep throughput of fit, samples/s (median of {args.throughput_rounds} "
                  f"interleaved rounds, each in a process of its own, of epochs of {samples} samples, "
                  f"no warm start, compilation excluded; load average now {_load()})")
            print(f"{'batch':>6}  {'threads':>7}  {'compiled':>10}  {'eager':>10}  {'baseline':>10}  "
                  f"{'compiled/baseline':>17}  {'eager/baseline':>14}  {'free gradV/baseline':>19}")
            for batch in batches:
                c, e = rates[("coils", batch, threads, True)], rates[("coils", batch, threads, False)]
                b, f = rates[("baseline", batch, threads, False)], rates[("free", batch, threads, False)]
                print(f"{batch:>6}  {threads:>7}  {c:>10,.0f}  {e:>10,.0f}  {b:>10,.0f}  {c / b:>16.2f}x  "
                      f"{e / b:>13.2f}x  {f / b:>18.2f}x")
            print("(free gradV: the eager step with gradV's cost removed, FreeGradientModel: it does strictly "
                  "less work than any eager step that computes gradV, so an eager step above it is noise)")
            for batch in batches:
                share = matrix_product_share(system, Dataset(train.x[:samples], train.u[:samples],
                                                             train.xdot[:samples]), model_config, batch, args.seed)
                ceiling = rates[("coils", batch, threads, True)] / share
                print(f"batch {batch}: matrix products take {100 * share:.0f}% of the compiled step (torch.profiler, "
                      f"estimate); with everything else free it could reach at most {ceiling:,.0f} samples/s, "
                      f"{ceiling / rates[('baseline', batch, threads, False)]:.2f}x the baseline")
            if threads != 2:
                two = rates[("coils", ours.batch_size, 2, True)]
                one = rates[("coils", ours.batch_size, threads, True)]
                print(f"{ours.batch_size:>6}  {2:>7}  {two:>10,.0f}  (compiled at 2 threads: "
                      f"{two / one:.2f}x its {threads}-thread rate)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
