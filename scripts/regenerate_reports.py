"""Regenerate reports/: per bundled system the trained model, its certificate and report, the
model after certificate-guided refinement with its certificate and report, and reports/index.html
with the before/after comparison (docs/design.md section 2, "report browsing").

    python scripts/regenerate_reports.py            # default settings, seed 0 (about 10 min a system)
    python scripts/regenerate_reports.py --quick    # 2 epochs on 20000 samples, 1 round, for development
    python scripts/regenerate_reports.py --verify-only  # re-verify the models already there
    python scripts/regenerate_reports.py --add-data     # the data-only stage on them, then re-verify
    python scripts/regenerate_reports.py --data-only    # only the data-only stage and certificates
    python scripts/regenerate_reports.py --data-only --verify-only  # re-verify the data-only models
    python scripts/regenerate_reports.py --reports-only  # re-render the reports of the certificates there
    python scripts/regenerate_reports.py --index-only

For each system NAME this runs, from the repository root,

    coils-train --system NAME -o reports/NAME/trained/model.pt --seed 0 --save-data reports/NAME/data.npz
    coils-verify reports/NAME/trained/model.pt --json reports/NAME/trained/certificate.json \
        --report reports/NAME/trained/report.html
    coils-refine reports/NAME/trained/model.pt --certificate reports/NAME/trained/certificate.json \
        -o build/refine/NAME
    coils-refine reports/NAME/model.pt --data-only -o build/refine/NAME-data
    coils-verify reports/NAME/model.pt --json reports/NAME/certificate.json --report reports/NAME/report.html
    coils-refine reports/NAME/model.pt --system docs/examples/data_only.py:NAME --data-only \
        -o build/refine/NAME-data-only
    coils-verify reports/NAME/data_only/model.pt --system docs/examples/data_only.py:NAME \
        --checks local_data --json reports/NAME/data_only/certificate.json --report reports/NAME/data_only/report.html
    python -m verify.report reports/NAME/certificate.json reports/NAME/model.pt --system NAME \
        -o reports/NAME/report.html --beside reports/NAME/data_only/certificate.json   # and the data-only
        # report (--system docs/examples/data_only.py:VANDERPOL, PENDULUM, BICYCLE) with the formula's beside it

(as ``python -m coils.cli``, ``python -m verify.commands._verify`` and ``python -m workflows.refine._cli``, so an
uninstalled checkout works too; every seed is 0), where reports/NAME/model.pt and
added.npz are copied from the best refinement round, then from the best data-only round (:func:`coils.checkpoint.copy_checkpoint`; the
training data is kept as reports/NAME/data.npz, so that verification never regenerates it: a
regeneration is not bitwise stable across CPUs) (every round stays in build/refine/NAME, which is not committed), then
renders reports/index.html from the certificates. For the systems of ``DATA_ONLY`` the last two
commands give the data-only certificate: the same weights, their data with closed-loop samples added
where the local-data check needs them under a system known only as a torch function and a stated
L_f (docs/examples/data_only.py), in reports/NAME/data_only/. The systems of ``TRAINED_ONLY`` are only
trained and verified, in reports/NAME/, and those of ``CHECKS`` by the checks named there. A verdict of fail or inconclusive is a result,
not an error; a usage or input error (exit code 2) stops the script.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coils.checkpoint import copy_checkpoint  # noqa: E402
from coils.errors import InputError  # noqa: E402
from coils.files import write_text_atomic  # noqa: E402
from verify import checks as registry  # noqa: E402
from verify.certificate import Certificate  # noqa: E402
from verify.report import INDEX_MARK, check_output_path, render_index, require_same_model  # noqa: E402

SYSTEMS = ("vanderpol", "pendulum", "bicycle", "unicycle", "cartpole", "quadrotor")
#: Trained and verified only, in reports/NAME/ (no trained/ folder): each refinement round of
#: these would re-verify a four- or six-state grid check, up to an hour on two cores.
TRAINED_ONLY = ("cartpole", "quadrotor")
#: The checks of the systems verified by fewer than all (the others get every check that applies):
#: the six-state quadrotor's grid check needs far more than its budget of 3,000,000 cells and CI's
#: hour, so its certificate holds the model and stability checks (about 8 minutes on two cores).
CHECKS = {"quadrotor": ["model", "stability"]}
#: The systems with a data-only certificate, and their object in :data:`DATA_ONLY_FILE`.
DATA_ONLY = {"vanderpol": "VANDERPOL", "pendulum": "PENDULUM", "bicycle": "BICYCLE"}
DATA_ONLY_FILE = "docs/examples/data_only.py"
#: The data-only stage's rounds: the pendulum's data reach their share in about four (bench/RESULTS.md).
DATA_ONLY_REFINE = ["--rounds", "6", "--budget-minutes", "40"]
QUICK = ["--epochs", "2", "--n-samples", "20000"]
QUICK_REFINE = ["--rounds", "1", "--samples", "2000", "--epochs", "1"]
VERDICTS = {0: "pass", 1: "fail", 3: "inconclusive"}


def _run(command: list, log: Path | None = None) -> int:
    """Run ``command`` from the repository root, every path in it relative to the root (so that
    nothing written under reports/ names this machine's folders); its standard output is echoed
    and, with ``log``, also written there (progress bars on standard error are only shown)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    command = [os.path.relpath(part, ROOT) if isinstance(part, Path) else part for part in command]
    print("$", " ".join(command), flush=True)
    done = subprocess.run(command, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    print(done.stdout, end="", flush=True)
    if log is not None:
        log.write_text(done.stdout)
    return done.returncode


def _verify(model: Path, folder: Path, system: str, checks: list[str] | None, quiet: bool) -> None:
    command = [sys.executable, "-m", "verify.commands._verify", model, "--system", system, "--json",
               folder / "certificate.json", "--report", folder / "report.html"]
    checks = checks or CHECKS.get(system)
    code = _run(command + (["--checks", *checks] if checks else []) + (["--quiet"] if quiet else []))
    if code not in VERDICTS:
        raise SystemExit(f"regenerate_reports: coils-verify failed for {model} (exit code {code})")


def regenerate_system(name: str, out: Path, scratch: Path, quick: bool, checks: list[str] | None,
                      quiet: bool) -> None:
    folder = out / name
    trained = folder if name in TRAINED_ONLY else folder / "trained"
    trained.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    (folder / "data.npz").unlink(missing_ok=True)
    train = [sys.executable, "-m", "coils.cli", "--system", name, "-o", trained / "model.pt", "--seed", "0",
             "--save-data", folder / "data.npz"]
    code = _run(train + (QUICK if quick else []) + (["--quiet"] if quiet else []), trained / "train.log")
    if code not in (0, 4):  # 4: written, but the closed loop's linearization is not Hurwitz (a result)
        raise SystemExit(f"regenerate_reports: coils-train failed for {name} (exit code {code})")
    _verify(trained / "model.pt", trained, name, checks, quiet)
    refined = time.perf_counter()
    if name in TRAINED_ONLY:
        print(f"{name}: trained and verified in {refined - start:.0f} s (not refined)", flush=True)
        return
    rounds = scratch / name
    if rounds.exists():
        shutil.rmtree(rounds)
    refine = [sys.executable, "-m", "workflows.refine._cli", trained / "model.pt", "--certificate",
              trained / "certificate.json", "-o", rounds]
    refine += QUICK_REFINE if quick else []
    code = _run(refine, folder / "refine.log")
    if code not in VERDICTS:
        raise SystemExit(f"regenerate_reports: coils-refine failed for {name} (exit code {code})")
    summary = json.loads((rounds / "refine.json").read_text()) if (rounds / "refine.json").is_file() else None
    best = summary["rounds"][summary["best_round"]] if summary else {"round": 0}
    for stale in ("model.pt", "added.npz", "refine.json", "train.log"):
        (folder / stale).unlink(missing_ok=True)
    source = (rounds / best["model"]).parent if best["round"] else trained
    copy_checkpoint(source / "model.pt", folder / "model.pt")  # with added.npz; data.npz named from there
    if summary:
        (folder / "refine.json").write_text(json.dumps(summary, indent=2) + "\n")
    add_data(name, out, scratch)
    _verify(folder / "model.pt", folder, name, checks, quiet)
    print(f"{name}: trained and verified in {refined - start:.0f} s, refined (best round {best['round']}) and "
          f"verified in {time.perf_counter() - refined:.0f} s", flush=True)


def add_data(name: str, out: Path, scratch: Path) -> None:
    """The data-only stage: ``coils-refine --data-only`` on reports/NAME/model.pt (the model is
    kept; samples on its closed loop are added where the local-data check needs them); the best
    round's model file (same weights, the data so far) and its samples replace reports/NAME's,
    and its record is kept as reports/NAME/data_refine.json."""
    folder, rounds = out / name, scratch / f"{name}-data"
    if rounds.exists():
        shutil.rmtree(rounds)
    command = [sys.executable, "-m", "workflows.refine._cli", folder / "model.pt", "--data-only", "-o", rounds]
    code = _run(command, folder / "data_refine.log")
    if code not in VERDICTS:
        raise SystemExit(f"regenerate_reports: coils-refine --data-only failed for {name} (exit code {code})")
    if not (rounds / "refine.json").is_file():
        return  # local_data passed already, with a level no data cap: nothing to add
    summary = json.loads((rounds / "refine.json").read_text())
    best = summary["rounds"][summary["best_round"]]
    if best["round"]:
        copy_checkpoint(rounds / best["model"], folder / "model.pt")
    (folder / "data_refine.json").write_text(json.dumps(summary, indent=2) + "\n")


def data_only(name: str, out: Path, scratch: Path, quiet: bool, refine: bool = True) -> None:
    """The data-only certificate of reports/NAME/model.pt (module docstring): with ``refine``,
    ``coils-refine --data-only`` under the system of :data:`DATA_ONLY_FILE` and the best round's
    model file (same weights, the data so far) copied to reports/NAME/data_only/ (the model
    itself where no round was needed); then ``local_data`` verified there."""
    system = f"{DATA_ONLY_FILE}:{DATA_ONLY[name]}"
    folder, target, rounds = out / name, out / name / "data_only", scratch / f"{name}-data-only"
    if refine:
        if rounds.exists():
            shutil.rmtree(rounds)
        target.mkdir(parents=True, exist_ok=True)
        command = [sys.executable, "-m", "workflows.refine._cli", folder / "model.pt", "--system", system,
                   "--data-only", *DATA_ONLY_REFINE, "-o", rounds]
        code = _run(command, target / "refine.log")
        if code not in VERDICTS:
            raise SystemExit(f"regenerate_reports: coils-refine --data-only failed for {name} (exit code {code})")
        for stale in ("model.pt", "data.npz", "added.npz", "refine.json"):
            (target / stale).unlink(missing_ok=True)
        summary = json.loads((rounds / "refine.json").read_text()) if (rounds / "refine.json").is_file() else None
        best = summary["rounds"][summary["best_round"]] if summary else {"round": 0}
        if best["round"]:  # the round's samples move with the model
            copy_checkpoint(rounds / best["model"], target / "model.pt")
        else:  # no round was needed: the model's own data files, named from data_only/
            copy_checkpoint(folder / "model.pt", target / "model.pt", carry=False)
        if summary:
            (target / "refine.json").write_text(json.dumps(summary, indent=2) + "\n")
    _verify(target / "model.pt", target, system, ["local_data"], quiet)
    side_by_side(name, out)


def side_by_side(name: str, out: Path) -> bool:
    """Re-render reports/NAME/report.html and reports/NAME/data_only/report.html, each with the
    other's ``local_data`` result beside its own (``python -m verify.report --beside``); nothing
    where either certificate has no ``local_data`` check (``--checks`` without it). Whether it did."""
    folders = (out / name, out / name / "data_only")
    if not all("local_data" in json.loads((folder / "certificate.json").read_text())["checks"] for folder in folders):
        return False
    systems = (name, f"{DATA_ONLY_FILE}:{DATA_ONLY[name]}")
    for (here, there), system in zip((folders, folders[::-1]), systems):
        _render(here, system, beside=there / "certificate.json")
    return True


def _render(folder: Path, system: str, beside: Path | None = None) -> None:
    """Re-render folder/report.html from its certificate and model (``python -m verify.report``),
    with the ``local_data`` result of the certificate ``beside`` next to its own, if given."""
    command = [sys.executable, "-m", "verify.report", folder / "certificate.json", folder / "model.pt", "--system",
               system, "-o", folder / "report.html", *(["--beside", beside] if beside is not None else [])]
    if _run(command) != 0:
        raise SystemExit(f"regenerate_reports: the report of {folder} could not be re-rendered")


def rerender(name: str, out: Path) -> None:
    """Every report of NAME re-rendered from the certificates and models there, nothing verified
    (after a change of the reports alone): the trained model's, the refined model's, and the
    data-only model's, those two each with the other's ``local_data`` result beside its own."""
    if name not in TRAINED_ONLY:
        _render(out / name / "trained", name)
    if not (name in DATA_ONLY and (out / name / "data_only" / "certificate.json").is_file() and side_by_side(name, out)):
        _render(out / name, name)


def write_index(out: Path, systems: list[str], force: bool = False) -> Path:
    """reports/index.html from every NAME/certificate.json found under ``out`` (with the trained
    model's NAME/trained/certificate.json and the before/after figure where it exists, and the
    data-only NAME/data_only/certificate.json beside it)."""
    from coils.checkpoint import load_checkpoint
    from verify.report import refinement_figure, svg_text

    entries = []
    for name in systems:
        path = out / name / "certificate.json"
        if not path.is_file():
            print(f"regenerate_reports: {path} missing; {name} left out of the index", file=sys.stderr)
            continue
        entry = {"name": name, "certificate": Certificate.read(path, claim_of=registry.claim_of), "report": f"{name}/report.html",
                 "certificate_file": f"{name}/certificate.json"}
        before = out / name / "trained" / "certificate.json"
        if before.is_file():
            entry["before"] = {"certificate": Certificate.read(before, claim_of=registry.claim_of), "report": f"{name}/trained/report.html",
                               "certificate_file": f"{name}/trained/certificate.json"}
            models = [load_checkpoint(out / name / where / "model.pt").model for where in ("trained", ".")]
            figure = refinement_figure((entry["before"]["certificate"], models[0]), (entry["certificate"], models[1]))
            entry["figure"] = svg_text(figure, f"refinement_{name}")
            summary = out / name / "refine.json"
            if summary.is_file():
                refine = json.loads(summary.read_text())
                best = refine["rounds"][refine["best_round"]]
                entry["refinement"] = {"rounds": len(refine["rounds"]) - 1, "best round": refine["best_round"],
                                       "samples added": best["samples_total"] - refine["rounds"][0]["samples_total"],
                                       "wall time (s)": round(refine.get("seconds", 0.0))}
        data_only = out / name / "data_only" / "certificate.json"
        if data_only.is_file():
            other = Certificate.read(data_only, claim_of=registry.claim_of)
            try:
                require_same_model(entry["certificate"], other, str(data_only))
                entry["data_only"] = {"certificate": other, "report": f"{name}/data_only/report.html",
                                      "certificate_file": f"{name}/data_only/certificate.json"}
            except InputError as exc:  # left from an earlier model: not shown beside this one
                print(f"regenerate_reports: {exc}; left out of the index", file=sys.stderr)
        entries.append(entry)
    index = check_output_path(out / "index.html", force, mark=INDEX_MARK)
    write_text_atomic(index, render_index(entries))
    print(f"index: {index} ({len(entries)} system{'' if len(entries) == 1 else 's'})")
    return index


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=SYSTEMS)
    parser.add_argument("--out", type=Path, default=ROOT / "reports", help="output folder (default reports/)")
    parser.add_argument("--quick", action="store_true", help=f"train with {' '.join(QUICK)} (development only)")
    parser.add_argument("--checks", nargs="+", help="checks coils-verify runs (default: all that apply)")
    parser.add_argument("--scratch", type=Path, default=ROOT / "build" / "refine",
                        help="where coils-refine keeps every round (default build/refine/, not committed)")
    parser.add_argument("--verify-only", action="store_true",
                        help="keep the trained and refined models, only re-verify them (after a change of the checks)")
    parser.add_argument("--add-data", action="store_true",
                        help="keep the models, run the data-only stage on the refined ones, then re-verify")
    parser.add_argument("--data-only", action="store_true",
                        help="keep the models, only run the data-only stage and verify its certificates "
                             "(with --verify-only: only re-verify the data-only models)")
    parser.add_argument("--reports-only", action="store_true",
                        help="keep the models and certificates, only re-render their reports (after a change of the "
                             "reports alone)")
    parser.add_argument("--index-only", action="store_true", help="only re-render index.html from the certificates")
    parser.add_argument("--force", action="store_true", help="overwrite an index.html that is not a CoILS index")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    made = lambda name: (args.out / name / "data_only" / "model.pt").is_file()  # a data-only model exists
    for name in [] if args.index_only else args.systems:
        if args.reports_only:
            rerender(name, args.out)
        elif args.data_only:
            if name in DATA_ONLY:
                data_only(name, args.out, args.scratch, args.quiet, refine=not args.verify_only or not made(name))
        elif args.verify_only or args.add_data:
            if args.add_data and name not in TRAINED_ONLY:
                add_data(name, args.out, args.scratch)
            for folder in ([] if name in TRAINED_ONLY else [args.out / name / "trained"]) + [args.out / name]:
                _verify(folder / "model.pt", folder, name, args.checks, args.quiet)
            if name in DATA_ONLY:
                data_only(name, args.out, args.scratch, args.quiet, refine=args.add_data or not made(name))
        else:
            regenerate_system(name, args.out, args.scratch, args.quick, args.checks, args.quiet)
            if name in DATA_ONLY:
                data_only(name, args.out, args.scratch, args.quiet)
    try:
        write_index(args.out, list(SYSTEMS), args.force)
    except (InputError, ValueError, OSError) as exc:
        print(f"regenerate_reports: error: {exc}", file=sys.stderr)
        return 2
    print(f"done in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
