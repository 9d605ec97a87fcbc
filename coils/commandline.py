"""What every command of the toolkit shares: argument errors, input errors, exit codes, threads.

``coils-train``, ``coils-figures``, ``coils-verify``, ``coils-refine`` and ``python -m
verify.report`` all run through :func:`run_command`: a usage error (argparse) or an
:class:`~coils.errors.InputError` is reported as one line on stderr, ``prog: error: ...``, with
exit code 2 and no traceback; ``--help`` exits 0.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Callable, Sequence

from coils.errors import InputError

#: Exit code of a usage or input error (docs/design.md section 7).
EXIT_USAGE = 2
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class OneLineArgumentParser(argparse.ArgumentParser):
    """argparse that reports a usage error in one line (``prog: error: message``), exit code 2."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


def name_choice(names: Sequence[str], flag: str) -> Callable[[str], str]:
    """An argparse ``type`` for one of ``names`` (a flag taking several, ``nargs="+"``): a list
    written with commas gets the hint to separate the names with spaces."""
    def parse(text: str) -> str:
        if text in names:
            return text
        parts = [part.strip() for part in text.split(",") if part.strip()]
        if "," in text and parts and all(part in names for part in parts):
            raise argparse.ArgumentTypeError(f"{text!r}: separate the names with spaces, not commas: "
                                             f"{flag} {' '.join(parts)}")
        raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {', '.join(names)})")

    parse.__name__ = "name"
    return parse


def single_threaded() -> None:
    """One thread for torch and for BLAS, here and in processes started from here.

    Verification runs many small batched operations whose cost two threads roughly quadruple on
    a 2-core machine through synchronisation (``bench/grid.py``). The environment variables
    reach child processes; :mod:`threadpoolctl` limits the BLAS already loaded in this one.
    """
    import torch
    from threadpoolctl import threadpool_limits

    for variable in _THREAD_VARIABLES:
        os.environ.setdefault(variable, "1")
    torch.set_num_threads(1)
    threadpool_limits(1)


def run_command(parser: argparse.ArgumentParser, body: Callable[[argparse.Namespace], int],
                argv: Sequence[str] | None = None, *, threads_one: bool = False) -> int:
    """Parse ``argv`` with ``parser`` and return ``body(args)``'s exit code.

    Usage errors and :class:`InputError` become one line on stderr and exit code 2;
    ``threads_one`` runs ``body`` with :func:`single_threaded` settings.
    """
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed its one-line usage error, or the help
        return EXIT_USAGE if exc.code else 0
    if threads_one:
        single_threaded()
    try:
        return body(args)
    except InputError as exc:
        one_line = " ".join(part.strip() for part in str(exc).splitlines() if part.strip())
        print(f"{parser.prog}: error: {one_line}", file=sys.stderr)
        return EXIT_USAGE
