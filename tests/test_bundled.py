"""The bundled models and certificates (reports/): consistent with their files, free of machine
paths, and not falsified by sampling or simulation of the true closed loop.

A passed region check claims that every true trajectory starting in the origin's component of
{V <= c} stays in it and reaches the excluded ball; Vdot < 0 there outside the ball. Dense
sampling and simulation cannot prove that, but they must never contradict it.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import coils
from coils.files import file_sha256
from coils.simulate import rollout, true_closed_loop
from verify import checks as registry
from verify.certificate import Certificate
from verify.checks._grid import region_mask, true_decrease_samples

ROOT = Path(__file__).resolve().parents[1]
REPORTS = ROOT / "reports"
SYSTEMS = sorted(path.parent.name for path in REPORTS.glob("*/certificate.json"))
MACHINE_PATH = re.compile(r"(?<![\w.:/])/(?:tmp|root|home|work|usr|Users|var)/")


def _bundled(name: str, where: str = ".") -> tuple[Certificate, coils.CoILSModel]:
    folder = REPORTS / name / where
    certificate = Certificate.read(folder / "certificate.json", claim_of=registry.claim_of)
    return certificate, coils.load_model(folder / "model.pt", name)


def test_there_are_bundled_systems():
    assert {"vanderpol", "pendulum", "bicycle", "unicycle", "cartpole"} <= set(SYSTEMS)
    assert all((REPORTS / name / "trained" / "certificate.json").is_file() for name in ("vanderpol", "unicycle"))


@pytest.mark.parametrize("folder", sorted(path.parent.relative_to(REPORTS).as_posix()
                                           for path in REPORTS.glob("*/**/certificate.json")))
def test_certificate_names_its_model_file_and_data(folder):
    name, folder = folder.split("/")[0], REPORTS / folder
    certificate = Certificate.read(folder / "certificate.json", claim_of=registry.claim_of)
    assert certificate.model["sha256"] == file_sha256(folder / "model.pt")
    checkpoint = coils.load_checkpoint(folder / "model.pt", name)
    assert checkpoint.dataset.get("kind") in ("file", "refined")  # carried as files: never regenerated


def test_no_file_under_reports_names_a_folder_of_the_machine_that_wrote_it():
    offenders = []
    for path in REPORTS.rglob("*"):
        if path.suffix in (".json", ".html", ".log", ".txt", ".csv"):
            for match in MACHINE_PATH.finditer(path.read_text(errors="replace")):
                offenders.append(f"{path.relative_to(ROOT)}: {match.group(0)}")
                break
    assert not offenders, offenders


@pytest.mark.slow
@pytest.mark.parametrize("name", SYSTEMS)
def test_region_claims_survive_dense_sampling_and_simulation(name):
    certificate, model = _bundled(name)
    model64 = model.double()
    system = model.system
    tested = 0
    for found in registry.region_checks():
        check = certificate.checks.get(found.name)
        if check is None or check.status != "pass":
            continue
        level = certificate.value(found.name, found.region.level_term)
        radius = certificate.value(found.name, "excluded_radius")
        points, inside = region_mask(model64, system, level, 151)
        outside_ball = np.linalg.norm(points, axis=1) > radius
        _, vdot = true_decrease_samples(model64, system, points[inside & outside_ball])
        assert (vdot < 0).all(), f"{found.name}: sampled true Vdot >= 0 inside the certified set"
        starts = points[inside][np.random.default_rng(0).choice(int(inside.sum()), 32, replace=False)]
        paths = rollout(true_closed_loop(system, model64), starts, 10.0, dt=0.025, bound=system.escape_box())
        assert not paths.escaped.any()
        with torch.no_grad():
            peak = np.max([model64.V(torch.as_tensor(x)).numpy() for x in paths.x], axis=0)
        assert (peak <= level * (1 + 1e-9)).all(), f"{found.name}: a simulated trajectory leaves {{V <= c}}"
        tested += 1
    assert tested or certificate.verdict != "pass"


#: What another x86-64 CPU changes: numpy's SIMD kernels (tanh, exp, sin, ...), OpenBLAS's dot
#: product kernels, torch's vectorised kernels and MKL's instruction set.
OTHER_CPU = {"NPY_DISABLE_CPU_FEATURES": "X86_V3", "OPENBLAS_CORETYPE": "Sandybridge",
             "ATEN_CPU_CAPABILITY": "default", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2"}


def _gate() -> dict[str, list[str]]:
    """reports/gate.txt: the checks each gated bundled model must pass."""
    gate = {}
    for line in (REPORTS / "gate.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            model, _, *checks = line.split()
            gate[Path(model).parent.name] = checks
    return gate


@pytest.mark.slow
@pytest.mark.parametrize("name", SYSTEMS)
def test_bundled_certificate_is_reproduced_by_coils_verify_with_another_cpus_kernels(name, tmp_path):
    """The one recomputation of each bundled certificate in CI: a fresh coils-verify of the
    bundled model under :data:`OTHER_CPU` gives its certificate.json (timings aside) and its proof
    files byte for byte, and its exit code is 0 with the checks of reports/gate.txt passed where
    the model is gated. (Without canonical values every bound of Van der Pol's differed in its
    last digits under these kernels, and the proof's hash too.)"""
    out = tmp_path / "certificate.json"
    environment = {**os.environ, **OTHER_CPU}
    code = subprocess.run([sys.executable, "-m", "verify.commands._verify", f"reports/{name}/model.pt", "--system",
                           name, "--json", str(out), "--quiet"], cwd=ROOT, env=environment, timeout=1800).returncode
    again, shipped = json.loads(out.read_text()), json.loads((REPORTS / name / "certificate.json").read_text())
    for document in (again, shipped):
        document.pop("timings")
    assert again == shipped
    proofs = sorted(p.name for p in tmp_path.glob("certificate.*.proof.*"))
    assert proofs == sorted(p.name for p in (REPORTS / name).glob("certificate.*.proof.*"))
    for proof in proofs:
        assert (tmp_path / proof).read_bytes() == (REPORTS / name / proof).read_bytes(), proof
    gated = _gate().get(name)
    if gated is not None:
        assert code == 0 and all(again["checks"][check]["status"] == "pass" for check in gated)
    else:
        assert code in (1, 3)
