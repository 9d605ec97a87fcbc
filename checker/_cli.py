"""``coils-check CERTIFICATE.json``: replay a certificate's proofs independently of the prover.

The proof of the region check the claim rests on is replayed: the local-data proof where the
claim rests on the ``local_data`` check (from the data and, where f has no formula, the stated
bounds; its claim is practical: an asymptotic one resting on it is refused), else the grid proof;
where the grid-based claim is asymptotic, or the claim, the required checks or a passed
stability check name the stability check, the stability proof too, and the claim is "replayed
whole" only when both are. An asymptotic claim that rests on the stability check alone (its
ellipsoid E in the region of attraction) is replayed from the stability proof alone, with the
claim's words (the check's sentence of the proven E) and its lower bound of E's share of X
(:func:`checker._stability.replay_stability`). A claim level it does not know is refused. Exit codes: 0
the claim is replayed; 1 it is not (one line on stdout: which proof, and what failed); 2 usage
or input error.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tqdm import tqdm

from checker._data import replay_local_data
from checker._replay import Rejected, claim_region, replay
from checker._stability import replay_stability
from coils.commandline import OneLineArgumentParser, run_command
from coils.errors import InputError
from coils.systems import get_system

#: The rungs of the claim ladder a certificate may state.
CLAIM_LEVELS = ("asymptotic", "practical", "none")


def _parser() -> argparse.ArgumentParser:
    p = OneLineArgumentParser(prog="coils-check", description="Replay the proof of the region check a certificate's claim "
                              "rests on (grid or local_data; for an asymptotic claim the stability proof too), "
                              "written beside it, in an arithmetic of its own, trusting none of the prover's bounds.",
                              epilog="exit codes: 0 replayed, 1 not replayed, 2 usage or input error")
    p.add_argument("certificate", help="certificate.json written by coils-verify (its proof files beside it)")
    p.add_argument("--model", help="the model file (default: the file the certificate names, beside it)")
    p.add_argument("--system", help="the system, where the certificate's is a Python file (never imported "
                                    "from the certificate's record)")
    p.add_argument("--data", help="the data of a local-data proof (default: the dataset the model file records); "
                                  "its digest must be the certificate's")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _system(certificate: dict, named: str | None):
    spec = (certificate.get("system") or {}).get("spec") or {}
    if named is not None:
        return get_system(named)
    if spec.get("kind") == "bundled":
        return get_system(str(spec.get("name")))
    raise InputError("the certificate's system is not a bundled one: name it with --system PATH:NAME")


def _run(args: argparse.Namespace) -> int:
    path = Path(args.certificate)
    try:
        certificate = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"cannot read certificate {path}: {exc.strerror or exc}") from None
    except ValueError:  # not UTF-8, not JSON, or a number too long to read
        raise InputError(f"{path} is not a certificate JSON file: coils-check expects the certificate .json that "
                         "coils-verify writes (MODEL.certificate.json by default), and the model file with --model "
                         "if it is not beside it") from None
    if not isinstance(certificate, dict) or not isinstance(certificate.get("model"), dict):
        raise InputError(f"{path} is not a certificate")
    try:
        return _replay_certificate(path, certificate, args)
    except (KeyError, IndexError, TypeError, AttributeError, ValueError) as exc:  # a shape verify never writes
        print(f"not replayed: the certificate is not of the shape coils-verify writes ({type(exc).__name__}: {exc})")
        return 1


def _replay_certificate(path: Path, certificate: dict, args: argparse.Namespace) -> int:
    """The replay of the claim of ``certificate`` (read from ``path``): its exit code."""
    named = Path(str(certificate["model"].get("path") or "")).name
    model = Path(args.model) if args.model else (path.with_name(named) if named else None)
    if model is None or not model.is_file():
        raise InputError(f"model file {model} not found; pass --model")
    system = _system(certificate, args.system)
    claim = certificate.get("claim") if isinstance(certificate.get("claim"), dict) else {}
    if claim.get("level") not in CLAIM_LEVELS:
        print(f"not replayed: the certificate's claim level {claim.get('level')!r} is none of {', '.join(CLAIM_LEVELS)}")
        return 1
    try:
        _check_shape(certificate)
        from_data = claim_region(claim) == "local_data"
    except Rejected as exc:
        print(f"not replayed: {exc}")
        return 1
    if from_data and claim.get("level") == "asymptotic":
        print("not replayed: the certificate's asymptotic claim rests on the local_data check, whose ball no "
              "stability proof continues (only the grid check's)")
        return 1
    if claim.get("checks") == ["stability"] and claim.get("level") == "asymptotic":
        return _replay_alone(path, model, system, args.quiet)
    asymptotic = not from_data and _rests_on_stability(certificate, claim)
    with tqdm(desc="coils-check", unit="box", disable=args.quiet or None, file=sys.stderr) as bar:
        if from_data:
            region, word = replay_local_data(path, model, system, args.data, lambda boxes: bar.update(boxes - bar.n)), \
                "local-data"
        else:
            region, word = replay(path, model, system, lambda boxes: bar.update(boxes - bar.n)), "grid"
        if not region.accepted:
            print(f"not replayed: the {word} proof: " + "; ".join(region.failures))
            return 1
        stability = replay_stability(path, model, system, lambda boxes: bar.update(region.boxes + boxes - bar.n),
                                     needs="link" if claim.get("level") == "asymptotic" else "proof") \
            if asymptotic else None
    print(f"replayed the {word} proof ({region.cells} cells, {region.boxes} boxes evaluated): {region.claim}")
    if stability is None:
        return 0
    if not stability.accepted:
        print("not replayed: the stability proof: " + "; ".join(stability.failures))
        return 1
    print(f"replayed the stability proof ({stability.boxes} boxes of the shell evaluated): {stability.claim}")
    print(f"replayed whole: the certificate's {claim['level']} claim (the grid and the stability proof)")
    return 0


def _replay_alone(path: Path, model: Path, system, quiet: bool) -> int:
    """The replay of an asymptotic claim that rests on the stability check's ellipsoid E alone."""
    with tqdm(desc="coils-check", unit="box", disable=quiet or None, file=sys.stderr) as bar:
        stability = replay_stability(path, model, system, lambda boxes: bar.update(boxes - bar.n), needs="alone")
    if not stability.accepted:
        print("not replayed: the stability proof: " + "; ".join(stability.failures))
        return 1
    print(f"replayed the stability proof ({stability.boxes} boxes of the shell evaluated): {stability.claim}")
    print("replayed whole: the certificate's asymptotic claim (E, from the stability proof alone)")
    return 0


def _check_shape(certificate: dict) -> None:
    """:class:`Rejected` where the certificate's checks are not an object of objects or its
    required checks not a list of names (what the replay reads of them, before it reads them)."""
    checks, required = certificate.get("checks"), certificate.get("required")
    if not isinstance(checks, dict) or not all(isinstance(entry, dict) for entry in checks.values()):
        raise Rejected("the certificate's checks are not an object of check entries")
    if required is not None and (not isinstance(required, list) or not all(isinstance(n, str) for n in required)):
        raise Rejected("the certificate's required checks are not a list of check names")


def _rests_on_stability(certificate: dict, claim: dict) -> bool:
    """Whether the stability proof must be replayed: the claim is asymptotic, or it or the
    certificate's required checks name the stability check, or that check says it passed (a
    certificate cannot skip the replay by how it labels its claim)."""
    stability = ((certificate.get("checks") or {}).get("stability") or {})
    named = [*(claim.get("checks") or []), *(certificate.get("required") or [])]
    return claim.get("level") == "asymptotic" or "stability" in named or stability.get("status") == "pass"


def main(argv: list[str] | None = None) -> int:
    return run_command(_parser(), _run, argv, threads_one=True)


if __name__ == "__main__":
    sys.exit(main())
