"""``coils-verify``: certify a trained CoILS model; the exit code gates CI (docs/design.md section 7).

Exit codes: 0 every required check passed (and the claim meets ``--require-claim`` and
``--min-area``); 1 a required check failed, or a threshold is not met; 2 usage or input error
(one line on stderr); 3 inconclusive (solver failure, budget spent).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from coils.commandline import OneLineArgumentParser, name_choice, run_command
from verify import checks as registry
from verify._certify import certify_file
from verify._settings import VerifySettings
from verify.certificate import (Certificate, ClaimLevel, ExitCode, Verdict, guard_certificate_path,
                                is_certificate_file, said, stale_attachments)


def _parser() -> argparse.ArgumentParser:
    defaults = VerifySettings()
    p = OneLineArgumentParser(
        prog="coils-verify",
        description="Certify what is proven about a trained CoILS model and the true closed loop.",
        epilog="exit codes: 0 every required check passed (and the claim meets --require-claim and --min-area), "
               "1 a required check failed or a threshold is not met, "
               "2 usage or input error, 3 inconclusive (solver failure or budget spent, or a pass only under "
               "assumptions without --accept-assumptions)")
    p.add_argument("model", help="model file written by coils-train")
    p.add_argument("--system", help="vanderpol, pendulum, bicycle, cartpole, quadrotor, unicycle or path/to/file.py:NAME "
                                    "(default: the system recorded in the model file)")
    p.add_argument("--data", help="dataset .npz/.csv (default: the one recorded in the model file, "
                                  "regenerated from its seed for a bundled system)")
    p.add_argument("--r", type=float, help="radius of the excluded ball N_r (default 0.1 x half-width of X)")
    p.add_argument("--excluded-fraction", type=float, default=defaults.excluded_fraction,
                   help="radius of the ball around the origin excluded by the "
                        f"{' and '.join(d.name for d in registry.region_checks())} checks, in "
                        f"half-widths of X (default {defaults.excluded_fraction:g})")
    p.add_argument("--json", help="certificate path (default: MODEL with suffix .certificate.json)")
    p.add_argument("--report", metavar="PATH", help="also write the HTML report of the certificate to PATH")
    names = registry.names()
    p.add_argument("--require", nargs="+", metavar="CHECK", type=name_choice(names, "--require"),
                   help="checks that gate the exit code (default: those the stability claim rests on: "
                        f"{', '.join(registry.stability_basis(names, True))} where f's formula is known, "
                        f"{', '.join(registry.stability_basis(names, False))} where it is not); one of {', '.join(names)}")
    p.add_argument("--require-claim", choices=[level.value for level in ClaimLevel if level != ClaimLevel.NONE],
                   help="exit 1 unless the stability claim is at least this (asymptotic: convergence to a proven, "
                        "locally exponentially stable equilibrium; practical: an invariant set whose trajectories "
                        "reach the excluded ball)")
    p.add_argument("--min-area", type=_fraction, metavar="FRACTION",
                   help="exit 1 unless the claim's certified share of X (its lower bound) is at least FRACTION")
    p.add_argument("--checks", nargs="+", metavar="CHECK", type=name_choice(names, "--checks"),
                   help="checks to run (default: every check that applies)")
    p.add_argument("--lipsdp-solver", default=defaults.lipsdp_solver,
                   help="cvxpy solver for LipSDP: auto (clarabel for small LMIs, CVXOPT for large) or a name")
    p.add_argument("--time-budget", type=float, default=defaults.time_budget,
                   help=f"seconds for the whole run of a two-state system, doubled for each further state; a spent budget ends "
                        f"checks inconclusive (default {defaults.time_budget:g})")
    p.add_argument("--seed", type=int, default=defaults.seed, help="seed of verification's random samples")
    p.add_argument("--workers", type=_workers, metavar="N",
                   help="worker processes of a local Dask cluster for the checks (1: none, every check in this "
                        "process; default: 2 where two CPU cores are available); the certificate is the same")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the checks on the existing Dask cluster of this scheduler (e.g. tcp://host:8786; "
                        "its workers need this toolkit installed) instead of a local one")
    p.add_argument("--accept-assumptions", action="store_true",
                   help="exit 0 also when a required check passes only under stated assumptions "
                        "(a Lipschitz bound stated by the user, data labels taken as exact values of f)")
    p.add_argument("--force", action="store_true", help="overwrite output files that are not certificates")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def _fraction(text: str) -> float:
    value = float(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {text}")
    return value


def _output_path(args: argparse.Namespace) -> Path:
    path = Path(args.json) if args.json else Path(args.model).with_suffix(".certificate.json")
    return guard_certificate_path(path, args.force)


def _print_summary(certificate: Certificate, path: Path, gate: list[str]) -> None:
    print(f"claim: {certificate.claim.line}")
    verdict, of_checks = certificate.verdict, certificate.verdict_of_checks
    because = f"; the required checks: {of_checks.value}, a threshold is not met" if verdict != of_checks else ""
    print(f"verdict: {verdict.value.upper()}  (required: {', '.join(certificate.required)}{because})")
    for reason in gate:
        print(f"  threshold not met: {reason}")
    for name, check in certificate.checks.items():
        print(f"  {name:<10} {check.status.value:<12} {check.summary}")
    for found in registry.registered():
        if found.print_terms and found.name in certificate.checks:
            for name, term in certificate.checks[found.name].terms.items():
                shown = said(term.value, "exact")  # the recorded value, as the certificate holds it
                print(f"    {name:<18} {shown:>14}  {term.kind:<12} {term.method}")
    print(f"certificate: {path}")


def _workers(text: str) -> int:
    """``--workers``: a whole number >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {value}")
    return value


def _previous_checks(path: Path) -> list[str] | None:
    """The checks of the certificate at ``path`` (None: no certificate there)."""
    if not is_certificate_file(path):
        return None
    document = json.loads(path.read_text())
    return list(document.get("checks") or {}) if isinstance(document.get("checks"), dict) else []


def _replaced_line(path: Path, previous: list[str], certificate: Certificate, removed: list[Path]) -> str:
    """One line: the certificate at ``path`` was replaced, and what it had that this one has not."""
    lost = [name for name in previous if name not in certificate.checks]
    line = f"replaced the certificate {path}"
    if lost:
        line += f" (it also had the checks {', '.join(lost)}, not run now)"
    if removed:
        line += f"; removed its proof file{'s' if len(removed) > 1 else ''} {', '.join(p.name for p in removed)}"
    return line


def _trained_on_line(certificate: Certificate) -> str | None:
    """One line where the system verified against is not the one the model file records."""
    system = certificate.system
    if system.get("matches_model", True):
        return None
    spec = system.get("model_spec") or {}
    trained = spec.get("name") if spec.get("kind") == "bundled" else f"{spec.get('path')}:{spec.get('object')}"
    return (f"notice: the model was trained on system {trained}, verified here against {system.get('name')} "
            f"({', '.join(system.get('differs_from_model') or [])} differ)")


def _exit_line(certificate: Certificate, code: int, path: Path) -> str:
    """The one line ``--quiet`` prints (on stderr) where the exit code is not 0."""
    unmet = certificate.thresholds_record()["unmet"]
    not_passed = [f"{name} {certificate.checks[name].status.value}" for name in certificate.required
                  if certificate.checks[name].status != Verdict.PASS]
    why = ("threshold not met: " + "; ".join(unmet) if code == ExitCode.FAIL and not not_passed
           else "required checks: " + ", ".join(not_passed))
    if certificate.verdict_of_checks == Verdict.PASS_UNDER_ASSUMPTIONS and code == ExitCode.INCONCLUSIVE:
        why += " (pass --accept-assumptions to accept them)"
    return f"coils-verify: exit {code}, verdict {certificate.verdict.value}: {why}; certificate: {path}"


def _run(args: argparse.Namespace) -> int:
    path = _output_path(args)
    if args.report:  # the report (matplotlib) is imported only for it: a run without one starts sooner
        from verify.report import check_output_path, report_from_model_file

        check_output_path(args.report, args.force, reserved=[path])
    settings = VerifySettings(r=args.r, lipsdp_solver=args.lipsdp_solver, time_budget=args.time_budget,
                              seed=args.seed, excluded_fraction=args.excluded_fraction)
    certificate = certify_file(args.model, system=args.system, data=args.data, settings=settings,
                               checks=args.checks, required=args.require, show_progress=not args.quiet,
                               workers=args.workers, scheduler=args.scheduler)
    certificate = certificate.with_thresholds(min_area=args.min_area, require_claim=args.require_claim,
                                              accept_assumptions=args.accept_assumptions)
    certificate = certificate.paths_relative_to(path.parent)  # as written, and as the report shows it
    previous = _previous_checks(path)
    removed = stale_attachments(path, certificate)
    certificate.write(path, force=True)  # the path was checked before the run
    if args.report:
        report_from_model_file(args.report, certificate, args.model, args.system, args.force)
    code = int(certificate.exit_code())
    trained_on = _trained_on_line(certificate)
    if trained_on:
        print(trained_on, file=sys.stderr)
    if not args.quiet:
        if previous is not None:
            print(_replaced_line(path, previous, certificate, removed))
        _print_summary(certificate, path, certificate.thresholds_record()["unmet"])
        print(f"exit code: {code}")
        if args.report:
            print(f"report: {args.report}")
    elif code != 0:
        print(_exit_line(certificate, code, path), file=sys.stderr)
    return code


def main(argv: list[str] | None = None) -> int:
    return run_command(_parser(), _run, argv, threads_one=True)


if __name__ == "__main__":
    sys.exit(main())
