"""Running checks: the primitives that certification (:mod:`verify._certify`) and the cluster's
tasks (:mod:`verify._cluster`) share.

:func:`context_for` builds what a check's ``run`` receives, :func:`run_checks` runs registered
checks in it (timed, an arithmetic failure inconclusive), and :func:`weights_sha256` names the
weights that every process checks.
"""
from __future__ import annotations

import copy
import hashlib
import time
from typing import Callable, Sequence

import coils
from coils.data import Dataset
from coils.systems import System
from verify import checks as registry
from verify._settings import VerifySettings
from verify.arithmetic._extract import model_spec
from verify.certificate import Check
from verify.checks import CheckContext


def run_checks(context: CheckContext, names: Sequence[str], done: Callable[[], None] = lambda: None) -> dict:
    """Run the registered checks ``names`` in order; each check's result by name.

    A check that stops on an arithmetic failure (a divisor or a tan argument whose enclosure
    meets a pole, an enclosure outside a function's domain, or two enclosures of one quantity
    that do not meet) is inconclusive, with the reason in one line: never a pass, never a
    traceback.
    """
    results = {}
    for name in names:
        context.stage(name)
        start = time.perf_counter()
        try:
            results[name] = registry.definition(name).run(context)
        except (ArithmeticError, ValueError, RuntimeError) as exc:
            reason = " ".join(str(exc).split()) or type(exc).__name__
            results[name] = Check(name, "inconclusive", {}, f"the check could not be completed ({type(exc).__name__}: "
                                  f"{reason}); nothing is established by it", {}, time.perf_counter() - start)
        done()
    return results


def context_for(model: coils.CoILSModel, system: System, dataset: Dataset | None, r: float, settings: VerifySettings,
                deadline: float, stage: Callable[[str], None]) -> CheckContext:
    """The context of checks run on a float64 copy of ``model``."""
    model64 = copy.deepcopy(model).double().eval()
    return CheckContext(model64=model64, spec=model_spec(model64), system=system, dataset=dataset, r=r,
                        settings=settings, deadline=deadline, stage=stage)


def weights_sha256(model: coils.CoILSModel) -> str:
    """SHA-256 of a model's weights (names, dtypes, shapes and bytes, in state-dict order): what a
    certificate of a model in memory, or of a model file, says it is about."""
    digest = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        tensor = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
        digest.update(tensor.numpy().tobytes())
    return digest.hexdigest()
