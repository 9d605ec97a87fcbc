"""``python -m verify.report CERT.json MODEL.pt -o report.html``: re-render the report of a certificate."""
from __future__ import annotations

import argparse
import os
from pathlib import Path
from urllib.parse import quote

from markupsafe import escape

from coils.commandline import OneLineArgumentParser, run_command
from coils.files import has_mark
from verify import checks as registry
from verify.certificate import Certificate
from verify.report import REPORT_MARK, check_output_path, report_from_model_file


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
    """``path`` as a link relative to the folder ``here``, percent-encoded (``#``, ``?``, bytes
    that are not UTF-8), and never read as a URL scheme."""
    relative = Path(os.path.relpath(path, here)).as_posix()
    link = quote(relative, errors="surrogateescape")
    return f"./{link}" if ":" in link.split("/", 1)[0] else link


def _its_report(path: Path, certificate: Certificate) -> Path | None:
    """The report.html beside a certificate file, if it is a CoILS report of that certificate
    (its model file's SHA-256 and its system's name shown in it)."""
    report = path.with_name("report.html")
    if not has_mark(report, REPORT_MARK):
        return None
    text = report.read_text(encoding="utf-8", errors="replace")
    shown = [str(certificate.model.get("sha256") or "\0"), escape(str(certificate.system.get("name", "\0")))]
    return report if all(part in text for part in shown) else None


def _beside(path: str, output: str) -> dict:
    """A certificate to show beside the report, with links relative to the report's folder."""
    here, path = Path(output).resolve().parent, Path(path).resolve()
    certificate = Certificate.read(path, claim_of=registry.claim_of)
    report = _its_report(path, certificate)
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
