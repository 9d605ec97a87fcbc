"""``coils-figures``: draw the paper's figures (Figs. 3-6) of a trained CoILS model as PNG files.

Usage::

    coils-figures MODEL [--system NAME|FILE.py:NAME] [-o DIR] [--seed N]

Exit codes: 0 figures written (their paths are printed, one a line); 2 usage or input error
(one line on stderr, no traceback).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from coils.checkpoint import load_checkpoint
from coils.commandline import OneLineArgumentParser, run_command
from coils.errors import InputError

PROG = "coils-figures"


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a nonnegative integer, got {text!r}")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog=PROG,
        description="Draw the CoILS paper's figures for a model file: closed-loop vector "
                    "fields, random trajectories, trajectories over level sets of V, and the "
                    "random-network projection figure (Section V-A).")
    parser.add_argument("model", metavar="MODEL", help="model file written by coils-train")
    parser.add_argument("--system", metavar="NAME|FILE.py:NAME", default=None,
                        help="true system (bundled name or a Python file naming a coils.System); "
                             "default: the system recorded in the model file")
    parser.add_argument("-o", "--out-dir", metavar="DIR", type=Path, default=Path("figures"),
                        help="directory for the PNG files (created if missing; default: ./figures)")
    parser.add_argument("--seed", metavar="N", type=_seed, default=0,
                        help="seed of the random initial states and of the random network "
                             "(default 0)")
    return parser


def _run(args) -> int:
    out_dir: Path = args.out_dir
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"output path {out_dir} exists and is not a directory")
    checkpoint = load_checkpoint(args.model, args.system)
    from coils.figures import save_all  # matplotlib loads only once the inputs are good

    try:
        paths = save_all(checkpoint.model, checkpoint.model.system, out_dir, seed=args.seed)
    except OSError as exc:
        raise InputError(f"cannot write figures to {out_dir}: {exc.strerror or exc}") from None
    for path in paths:
        print(path)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run ``coils-figures``; returns the exit code."""
    return run_command(_parser(), _run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
