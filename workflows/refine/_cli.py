"""``coils-refine``: certificate-guided refinement of a trained model (see :mod:`workflows.refine._refine`).

Exit codes as for ``coils-verify``: 0 the best round passes every required check, 1 it fails
one, 2 usage or input error, 3 inconclusive (budget spent, or data needed that only the user
can measure) or passed only under the system's stated assumptions (the last line says which).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from tqdm import tqdm

from coils.checkpoint import load_checkpoint
from coils.commandline import OneLineArgumentParser, name_choice, run_command
from verify import ExitCode, VerifySettings, Verdict
from workflows.refine._plan import RefineSettings, default_required, guiding_checks
from workflows.refine._refine import refine


@contextlib.contextmanager
def _bar(description: str, total: int, unit: str):
    with tqdm(total=total, desc=description, unit=unit, file=sys.stderr) as bar:
        yield lambda: bar.update(1)


def _parser() -> argparse.ArgumentParser:
    defaults = RefineSettings()
    p = OneLineArgumentParser(
        prog="coils-refine",
        description="Sample new data where a model's certificate failed, fine-tune, re-verify, repeat.",
        epilog="every round's data, model and certificate are kept in OUT/round_K/; OUT/refine.json lists them")
    p.add_argument("model", help="model file written by coils-train (never modified)")
    p.add_argument("--certificate", help="its certificate from coils-verify (default: verify it first)")
    p.add_argument("--system", help="vanderpol, pendulum, bicycle, cartpole, unicycle or path/to/file.py:NAME (default: recorded)")
    p.add_argument("--data", help="dataset .npz/.csv the model was trained on (default: the recorded one)")
    p.add_argument("-o", "--out", help="directory for the rounds (default: MODEL with suffix .refine); "
                                       "must not exist or be empty")
    p.add_argument("--require", nargs="+", metavar="CHECK", type=name_choice(guiding_checks(), "--require"),
                   help=f"checks that must pass (default: {' and '.join(default_required(True))} where the system "
                        f"has sound bounds of f, else {' and '.join(default_required(False))})")
    p.add_argument("--rounds", type=int, default=defaults.rounds, help=f"at most this many rounds (default {defaults.rounds})")
    p.add_argument("--samples", type=int, default=defaults.samples_per_round,
                   help=f"new samples per round (default {defaults.samples_per_round})")
    p.add_argument("--epochs", type=int, default=defaults.epochs, help=f"fine-tuning epochs per round (default {defaults.epochs})")
    p.add_argument("--lr", type=float, default=defaults.lr, help=f"fine-tuning learning rate (default {defaults.lr:g})")
    p.add_argument("--reshape-steps", type=int, default=defaults.reshape_steps,
                   help=f"steps of reshaping V in a round once the grid check passes or after a fine-tuning round "
                        f"that left it failing (0: keep the model and only add data; default {defaults.reshape_steps})")
    p.add_argument("--budget-minutes", type=float, default=defaults.budget_seconds / 60,
                   help=f"wall-clock budget of the whole refinement (default {defaults.budget_seconds / 60:g})")
    p.add_argument("--seed", type=int, default=defaults.seed, help="seed of the new samples")
    p.add_argument("--data-only", action="store_true",
                   help="keep the model; only add samples on the closed loop where the local_data check needs "
                        "them, round by round, until it passes (default --require: local_data)")
    p.add_argument("--measure", action="store_true",
                   help="never call the system's f: write the states and inputs where data is needed to "
                        "OUT/round_1/needed_states.csv and stop")
    p.add_argument("--measured", metavar="FILE",
                   help="a data file of your measurements (.csv with columns x*, u*, xdot*, or .npz): the first "
                        "round adds them to the model's data and verifies (with --measure, the next round writes "
                        "the states to measure next)")
    p.add_argument("--quiet", action="store_true", help="no per-round output")
    return p


def _run(args: argparse.Namespace) -> int:
    settings = RefineSettings(rounds=args.rounds, samples_per_round=args.samples, epochs=args.epochs,
                              lr=args.lr, budget_seconds=60 * args.budget_minutes, seed=args.seed,
                              data_only=args.data_only, measure=args.measure, reshape_steps=args.reshape_steps)
    out = Path(args.out) if args.out else Path(args.model).with_suffix(".refine")
    required = args.require
    if required is None:
        required = default_required(load_checkpoint(args.model, args.system).model.system.has_component_form,
                                    args.data_only)
    quiet = args.quiet
    result = refine(args.model, out, system=args.system, data=args.data, measured=args.measured,
                    certificate_path=args.certificate,
                    required=required, settings=settings, verify_settings=VerifySettings(),
                    log=(lambda line: None) if quiet else print,
                    progress=(lambda *a: contextlib.nullcontext(lambda: None)) if quiet else _bar,
                    show_progress=not quiet)
    best = result["rounds"][result["best_round"]]
    if not quiet:
        if result["data_needed"]:
            written = (f"; the states to measure are in {os.path.normpath(out / result['data_needed'])} (the record in "
                       f"{out / 'refine.json'}); continue from this model with --measured FILE")
        elif len(result["rounds"]) > 1:
            written = f"; rounds in {out}"
        elif (out / "refine.json").is_file():
            written = f"; no round made, the record is in {out}"
        else:
            written = "; nothing written"
        print(f"best: round {best['round']} ({os.path.normpath(out / best['model'])}), verdict {best['verdict']}"
              + written)
    if result["data_needed"]:
        return int(ExitCode.INCONCLUSIVE)
    return int(ExitCode.of(Verdict(result["verdict"])))  # from checks this run computed on the best model


def main(argv: list[str] | None = None) -> int:
    return run_command(_parser(), _run, argv, threads_one=True)


if __name__ == "__main__":
    sys.exit(main())
