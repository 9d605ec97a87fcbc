"""``coils-train``: train a CoILS model on a bundled or user system and write a model file."""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from tqdm import tqdm

from coils.checkpoint import check_writable, save_checkpoint
from coils.closed_loop import closed_loop_summary, linearization_summary
from coils.config import ModelConfig, TrainConfig
from coils.data import (Dataset, check_dataset_writable, labels_beyond_rounding, load_dataset, sample_dataset,
                        save_dataset)
from coils.commandline import OneLineArgumentParser, run_command
from coils.errors import InputError
from coils.simulate import convergence_fraction
from coils.systems import System, get_system
from coils.train import train


def _parser() -> argparse.ArgumentParser:
    defaults = TrainConfig()
    p = OneLineArgumentParser(
        prog="coils-train",
        description="Train a CoILS model (nominal model, saturated controller, Lyapunov function).")
    p.add_argument("--system", default="vanderpol",
                   help="vanderpol, pendulum, bicycle, cartpole, quadrotor, unicycle, or path/to/file.py:NAME (default vanderpol)")
    p.add_argument("-o", "--output", default="model.pt", help="model file to write (default model.pt)")
    p.add_argument("--data", help="dataset .npz or .csv with x, u, xdot (default: sample the system)")
    p.add_argument("--save-data", help="also write the dataset used to this .npz file; the model file then records that file "
                                       "(relative to the model file) instead of a seed to regenerate it from")
    p.add_argument("--n-samples", type=int, default=defaults.n_samples, help="samples drawn when no --data")
    p.add_argument("--epochs", type=int, default=defaults.epochs, help="0 writes an untrained model")
    p.add_argument("--batch-size", type=int, default=defaults.batch_size)
    p.add_argument("--lr", type=float, default=defaults.lr)
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--alpha", type=float, help="decay rate alpha (default: the system's)")
    p.add_argument("--variant", choices=("general", "control_affine"), default="general")
    p.add_argument("--local-lqr", choices=("auto", "on", "off"), default=defaults.local_lqr,
                   help="start the controller and V from the LQR of the data's local linear model at the origin, and penalise "
                        "a linearization there that is not Hurwitz with a margin (default auto: on from 4 states)")
    p.add_argument("--local-radius", type=float, default=defaults.local_radius,
                   help="outer radius, in half-widths of X, of the states near the origin where the local LQR's penalty "
                        f"charges V's decrease (default {defaults.local_radius:g})")
    p.add_argument("--local-attack-steps", type=int, default=defaults.local_attack_steps,
                   help="redraw those states every epoch and move them this many gradient-ascent steps towards "
                        f"counterexamples of that decrease (default {defaults.local_attack_steps}: drawn once)")
    p.add_argument("--no-compile", action="store_true",
                   help="train eagerly, without torch.compile (it rounds differently; the model file records which)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _file_record(path: str | Path, output: Path, data: Dataset) -> dict:
    """A dataset file as the model file records it: its path relative to the model file's folder
    (so that the two can move together), digest and size."""
    return {"kind": "file", "path": os.path.relpath(Path(path).resolve(), output.resolve().parent),
            "digest": data.digest, "n": len(data)}


def _dataset(args: argparse.Namespace, system: System, config: TrainConfig) -> tuple[Dataset, dict]:
    if args.data:
        data = load_dataset(args.data, system)
        mismatch = labels_beyond_rounding(data, system)
        if mismatch:
            print(f"coils-train: warning: {mismatch}; training goes on, and coils-verify's data checks will fail "
                  "(pass --system for the system that produced the data)", file=sys.stderr)
        return data, _file_record(args.data, Path(args.output), data)
    if not system.simulates:
        raise InputError(f"system {system.name} has no dynamics to sample; pass --data")
    data = sample_dataset(system, config.n_samples, config.seed)
    return data, {"kind": "sampled", "seed": config.seed, "n": len(data), "digest": data.digest}


def run(args: argparse.Namespace) -> int:
    system = get_system(args.system)
    output = Path(args.output)
    check_writable(output)  # before training, so that a bad path costs nothing
    if args.save_data:
        check_dataset_writable(args.save_data)
    config = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                         n_samples=args.n_samples, seed=args.seed, local_lqr=args.local_lqr,
                         local_radius=args.local_radius, local_attack_steps=args.local_attack_steps,
                         compile=not args.no_compile)
    model_config = ModelConfig(alpha=args.alpha, variant=args.variant)
    data, data_record = _dataset(args, system, config)
    if args.save_data:  # the model then names the saved file: its bytes, unlike a regeneration, are stable
        save_dataset(args.save_data, data)
        seed = {"sampled_seed": data_record["seed"]} if data_record["kind"] == "sampled" else {}
        data_record = {**_file_record(args.save_data, output, data), **seed}
    start = time.perf_counter()
    with tqdm(total=config.epochs, desc="training", unit="epoch", disable=args.quiet or None,
              file=sys.stderr) as bar:
        def progress(epoch: int, epochs: int, loss: float) -> None:
            bar.set_postfix(loss=f"{loss:.3g}")
            bar.update(1)
        result = train(system, data, model_config, config, progress)
    metrics = {**result.metrics, "train_seconds": time.perf_counter() - start,
               "loss_history": list(result.loss_history)}
    if system.simulates:
        metrics["true_convergence_fraction"] = convergence_fraction(system, result.model, seed=config.seed)
    save_checkpoint(output, result.model, train_config=config, dataset=data_record, metrics=metrics)
    v = metrics["validation"]
    print(f"wrote {output}  (system {system.name}, seed {config.seed}, {len(data)} samples, "
          f"{metrics['train_seconds']:.1f} s)")
    print(f"validation residual ||xdot - f*(x,u)||: mean {v['residual_mean']:.4g}, "
          f"p99 {v['residual_p99']:.4g}, max {v['residual_max']:.4g} (n = {v['n']})")
    print(closed_loop_summary(metrics["closed_loop"]))
    if "true_convergence_fraction" in metrics:
        print(f"true closed loop reaches ||x|| <= 0.1 half-width(X) within 10 s from "
              f"{100 * metrics['true_convergence_fraction']:.1f}% of 1000 random initial states")
    print(linearization_summary(metrics["linearization"]))
    return _not_stabilizing(metrics["linearization"], trained=config.epochs > 0)


#: coils-train's exit code where the model file is written but, after training, the true closed
#: loop's linearization at the origin is not Hurwitz.
NOT_STABILIZING = 4


def _not_stabilizing(lin: dict, trained: bool) -> int:
    """Where after training the closed loop's linearization at the origin is not Hurwitz, one
    line on stderr; and exit code :data:`NOT_STABILIZING` where the true closed loop's decides
    (the data's local linear model is an estimate too rough to decide an exit code: only the
    line). An untrained model (``--epochs 0``) is not expected to stabilize: nothing."""
    if lin["hurwitz"] is not False or not trained:
        return 0
    true = lin["decides"] == "true"
    which = "the true closed loop's linearization" if true else "the linearization of the data's local linear model"
    print(f"coils-train: warning: {which} at the origin is not Hurwitz (largest real part of its eigenvalues "
          f"{lin[lin['decides']]:+.3g} >= 0, an estimate): the origin is not an exponentially stable equilibrium of "
          "the trained closed loop, so coils-verify's asymptotic claim cannot hold there (a practical one still may); "
          "the model file is written", file=sys.stderr)
    return NOT_STABILIZING if true else 0


def main(argv: list[str] | None = None) -> int:
    return run_command(_parser(), run, argv)


if __name__ == "__main__":
    sys.exit(main())
