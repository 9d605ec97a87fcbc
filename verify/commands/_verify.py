"""``coils-verify``: certify a trained CoILS model; the exit code gates CI (DESIGN section 7).

Exit codes: 0 every required check passed; 1 a required check failed; 2 usage or input error
(one line on stderr); 3 inconclusive (solver failure, budget spent).
"""
from __future__ import annotations

import os

# One thread for BLAS and torch, set before numpy and torch load: verification runs many small
# batched operations whose cost two threads roughly quadruple on a 2-core machine through
# synchronisation (measured: whole run 47 s single-threaded against 215 s, bench/grid.py).
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402  (after the thread settings)
import json
import sys
from pathlib import Path

import torch  # noqa: E402

from coils.errors import InputError, OneLineArgumentParser
from verify.certificate._certificate import EXIT_CODES, EXIT_USAGE, write_certificate
from verify.report._html import check_output_path, report_from_model_file
from verify._certify import CHECKS, run_verification
from verify._settings import VerifySettings


def _parser() -> argparse.ArgumentParser:
    defaults = VerifySettings()
    p = OneLineArgumentParser(
        prog="coils-verify",
        description="Certify what is proven about a trained CoILS model and the true closed loop.",
        epilog="exit codes: 0 every required check passed, 1 a required check failed, "
               "2 usage or input error, 3 inconclusive (solver failure or budget spent)")
    p.add_argument("model", help="model file written by coils-train")
    p.add_argument("--system", help="vanderpol, pendulum, bicycle or path/to/file.py:NAME "
                                    "(default: the system recorded in the model file)")
    p.add_argument("--data", help="dataset .npz/.csv (default: the one recorded in the model file, "
                                  "regenerated from its seed for a bundled system)")
    p.add_argument("--r", type=float, help="radius of the excluded ball N_r (default 0.1 x half-width of X)")
    p.add_argument("--excluded-fraction", type=float, default=defaults.excluded_fraction,
                   help="radius of the ball around the origin excluded by the grid and local_data checks, in "
                        f"half-widths of X (default {defaults.excluded_fraction:g})")
    p.add_argument("--json", help="certificate path (default: MODEL with suffix .certificate.json)")
    p.add_argument("--report", metavar="PATH", help="also write the HTML report of the certificate to PATH")
    p.add_argument("--require", nargs="+", metavar="CHECK", choices=CHECKS,
                   help=f"checks that gate the exit code (default: every check run); one of {', '.join(CHECKS)}")
    p.add_argument("--checks", nargs="+", metavar="CHECK", choices=CHECKS,
                   help="checks to run (default: every check that applies)")
    p.add_argument("--lipsdp-solver", default=defaults.lipsdp_solver,
                   help="cvxpy solver for LipSDP: auto (clarabel for small LMIs, CVXOPT for large) or a name")
    p.add_argument("--time-budget", type=float, default=defaults.time_budget,
                   help=f"seconds for the whole run; a spent budget ends checks inconclusive (default {defaults.time_budget:g})")
    p.add_argument("--seed", type=int, default=defaults.seed, help="seed of verification's random samples")
    p.add_argument("--workers", type=int, choices=(1, 2),
                   help="processes for the checks; with 2, grid and local_data run in a second one "
                        "(default: 2 where two CPU cores are available); the certificate is the same")
    p.add_argument("--force", action="store_true", help="overwrite output files that are not certificates")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def _output_path(args: argparse.Namespace) -> Path:
    path = Path(args.json) if args.json else Path(args.model).with_suffix(".certificate.json")
    if path.is_dir():
        raise InputError(f"certificate path {path} is a directory")
    if not path.parent.is_dir():
        raise InputError(f"directory of the certificate path {path} does not exist")
    if path.exists() and not args.force:
        try:
            existing = json.loads(path.read_text())
            is_certificate = isinstance(existing, dict) and "schema_version" in existing
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            is_certificate = False
        if not is_certificate:
            raise InputError(f"{path} exists and is not a certificate; pass --force to overwrite it")
    return path


def _print_summary(certificate: dict, path: Path) -> None:
    print(f"verdict: {certificate['verdict'].upper()}  (required: {', '.join(certificate['required'])})")
    for name, check in certificate["checks"].items():
        print(f"  {name:<10} {check['status']:<12} {check['summary']}")
    for name, term in certificate["checks"].get("theorem2", {}).get("terms", {}).items():
        value = term["value"]
        shown = "n/a" if value is None else (f"{value:.6g}" if isinstance(value, float) else str(value))
        print(f"    {name:<18} {shown:>14}  {term['kind']:<12} {term['method']}")
    print(f"certificate: {path}")


def main(argv: list[str] | None = None) -> int:
    torch.set_num_threads(1)  # also when imported after torch was already loaded
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed its one-line usage error
        return EXIT_USAGE if exc.code else 0
    try:
        if not args.time_budget > 0:
            raise InputError(f"--time-budget must be positive, got {args.time_budget:g}")
        if not 0 < args.excluded_fraction < 1:
            raise InputError(f"--excluded-fraction must lie in (0, 1), got {args.excluded_fraction:g}")
        path = _output_path(args)
        if args.report:
            check_output_path(args.report, args.force, reserved=[path])
        settings = VerifySettings(r=args.r, lipsdp_solver=args.lipsdp_solver, time_budget=args.time_budget,
                                  seed=args.seed, excluded_fraction=args.excluded_fraction)
        certificate = run_verification(args.model, system=args.system, data=args.data, settings=settings,
                                       checks=args.checks, required=args.require, show_progress=not args.quiet,
                                       workers=args.workers)
    except InputError as exc:
        print(f"coils-verify: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    write_certificate(path, certificate)
    if args.report:
        try:
            report_from_model_file(args.report, certificate, args.model, args.system, args.force)
        except InputError as exc:
            print(f"coils-verify: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    if not args.quiet:
        _print_summary(certificate, path)
        if args.report:
            print(f"report: {args.report}")
    return EXIT_CODES[certificate["verdict"]]


if __name__ == "__main__":
    sys.exit(main())
