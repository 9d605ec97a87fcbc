"""``python -m verify.report CERT.json MODEL.pt -o report.html``: re-render the report of a certificate."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from coils.commandline import OneLineArgumentParser, run_command
from verify import checks as registry
from verify.certificate import Certificate
from verify.report import check_output_path, report_from_model_file


def _parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(prog="python -m verify.report",
                                   description="Render the HTML report of an existing certificate.")
    parser.add_argument("certificate", help="certificate.json written by coils-verify")
    parser.add_argument("model", help="the model file the certificate is about (for the figures)")
    parser.add_argument("-o", "--output", required=True, help="report path (.html)")
    parser.add_argument("--system", help="system spec, if it differs from the one recorded in the model file")
    parser.add_argument("--beside", action="append", default=[], metavar="CERT.json",
                        help="a certificate of the same weights (for example its data-only one) whose local_data result "
                             "is shown beside this one's, linked with the report.html next to it (repeatable)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing file that is not a report")
    return parser


def _beside(path: str, output: str) -> dict:
    """A certificate to show beside the report, with links relative to the report's folder."""
    here, path = Path(output).resolve().parent, Path(path).resolve()
    report = path.with_name("report.html")
    return {"certificate": Certificate.read(path, claim_of=registry.claim_of),
            "certificate_file": Path(os.path.relpath(path, here)).as_posix(),
            "report": Path(os.path.relpath(report, here)).as_posix() if report.is_file() else None}


def _run(args: argparse.Namespace) -> int:
    check_output_path(args.output, args.force, reserved=[args.certificate, *args.beside])
    certificate = Certificate.read(args.certificate, claim_of=registry.claim_of)
    beside = [_beside(path, args.output) for path in args.beside]
    report_from_model_file(args.output, certificate, args.model, args.system, args.force, beside)
    print(f"report: {args.output}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_command(_parser(), _run, argv)
