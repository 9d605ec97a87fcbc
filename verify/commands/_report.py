"""``python -m verify.report CERT.json MODEL.pt -o report.html``: re-render the report of a certificate."""
from __future__ import annotations

import argparse
import os
from pathlib import Path
from urllib.parse import quote

from coils.commandline import OneLineArgumentParser, run_command
from verify import checks as registry
from verify.certificate import Certificate
from verify.report import check_output_path, is_report_of, report_from_model_file


def _parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(prog="python -m verify.report",
                                   description="Render the HTML report of an existing certificate.")
    parser.add_argument("certificate", help="certificate.json written by coils-verify")
    parser.add_argument("model", help="the model file the certificate is about (for the figures)")
    parser.add_argument("-o", "--output", required=True, help="report path (.html)")
    parser.add_argument("--system", help="system spec, if it differs from the one recorded in the model file")
    parser.add_argument("--beside", action="append", default=[], metavar="CERT.json",
                        help="another certificate of the same model on the same X and U (for example its data-only "
                             "one) whose local_data result is shown beside this one's, linked with the report.html "
                             "next to it where that is its report (repeatable)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing file that is not a report")
    return parser


def _link(path: Path, here: Path) -> str:
    """``path`` as a link relative to the folder ``here``, percent-encoded (``#``, ``?``, ``:``,
    so never read as a URL scheme, and bytes that are not UTF-8)."""
    return quote(Path(os.path.relpath(path, here)).as_posix(), errors="surrogateescape")


def _beside(path: str, output: str) -> dict:
    """A certificate to show beside the report, with links relative to the report's folder."""
    here, path = Path(output).resolve().parent, Path(path).resolve()
    certificate = Certificate.read(path, claim_of=registry.claim_of)
    report = path.with_name("report.html")
    report = report if is_report_of(report, certificate) else None
    return {"certificate": certificate, "certificate_file": _link(path, here), "report_path": report,
            "report": _link(report, here) if report else None}


def _run(args: argparse.Namespace) -> int:
    certificate = Certificate.read(args.certificate, claim_of=registry.claim_of)
    beside = [_beside(path, args.output) for path in args.beside]
    reports = [entry["report_path"] for entry in beside if entry["report_path"]]
    check_output_path(args.output, args.force, reserved=[args.certificate, *args.beside, *reports])
    report_from_model_file(args.output, certificate, args.model, args.system, args.force, beside)
    print(f"report: {args.output}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_command(_parser(), _run, argv)
