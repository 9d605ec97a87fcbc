"""The bundled models and certificates (reports/): consistent with their files, free of machine
paths, and not falsified by sampling or simulation of the true closed loop.

A passed region check claims that every true trajectory starting in the origin's component of
{V <= c} stays in it and reaches the excluded ball; Vdot < 0 there outside the ball. Dense
sampling and simulation cannot prove that, but they must never contradict it.
"""
from __future__ import annotations

import functools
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
#: The data-only certificates (scripts/regenerate_reports.py): each model's data under a system
#: known only as a torch function and a stated Lipschitz bound, certified by local_data alone.
DATA_ONLY = sorted(path.parent.relative_to(REPORTS).as_posix() for path in REPORTS.glob("*/data_only/certificate.json"))
#: The trained models before refinement (reports/NAME/trained/), verified with every check.
TRAINED = sorted(path.parent.relative_to(REPORTS).as_posix() for path in REPORTS.glob("*/trained/certificate.json"))
MACHINE_PATH = re.compile(r"(?<![\w.:/])/(?:tmp|root|home|work|usr|Users|var)/")


def _bundled(name: str, where: str = ".") -> tuple[Certificate, coils.CoILSModel]:
    folder = REPORTS / name / where
    certificate = Certificate.read(folder / "certificate.json", claim_of=registry.claim_of)
    return certificate, coils.load_model(folder / "model.pt", name)


def test_there_are_bundled_systems():
    assert {"vanderpol", "pendulum", "bicycle", "unicycle", "cartpole", "quadrotor"} <= set(SYSTEMS)
    assert all((REPORTS / name / "trained" / "certificate.json").is_file() for name in ("vanderpol", "unicycle"))
    assert DATA_ONLY == ["bicycle/data_only", "pendulum/data_only", "vanderpol/data_only"]
    assert TRAINED == ["bicycle/trained", "pendulum/trained", "unicycle/trained", "vanderpol/trained"]


def _system_argument(folder: str) -> str:
    """``--system`` for a bundled certificate's folder: the bundled name, or FILE:OBJECT of the
    system file its certificate records (relative to the certificate)."""
    spec = json.loads((REPORTS / folder / "certificate.json").read_text())["system"]["spec"]
    if spec["kind"] == "bundled":
        return spec["name"]
    return f"{os.path.relpath((REPORTS / folder / spec['path']).resolve(), ROOT)}:{spec['object']}"


def test_the_readmes_data_only_command_is_the_one_that_reproduces_its_certificate():
    """The README's data-only example is run, as written, by the recomputation below (which adds
    only --json, --quiet and another CPU's kernels)."""
    lines = [line for line in (ROOT / "README.md").read_text().splitlines() if "data_only.py:" in line]
    assert len(lines) == 1 and lines[0].startswith("coils-verify ")
    argv = lines[0].split()
    folder = Path(argv[1]).parent.relative_to("reports").as_posix()
    assert folder in DATA_ONLY
    assert argv[2:] == ["--system", _system_argument(folder), *_checks_argument(folder)]


def test_the_data_only_systems_are_the_bundled_ones_and_their_stated_bounds_hold():
    """docs/examples/data_only.py: each torch function is the bundled formula, and each stated
    bound is above the Jacobian norms sampled by autograd (at random points and X x U's
    corners, where these systems' norms peak; the per-box bound on random boxes and points)."""
    import importlib.util
    import itertools

    spec = importlib.util.spec_from_file_location("data_only", ROOT / "docs" / "examples" / "data_only.py")
    examples = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(examples)
    rng = np.random.default_rng(0)
    for name, twin in (("vanderpol", examples.VANDERPOL), ("pendulum", examples.PENDULUM),
                       ("bicycle", examples.BICYCLE)):
        bundled = coils.get_system(name)
        lo = np.array([*bundled.x_lb, *(-np.asarray(bundled.u_lim))])
        hi = np.array([*bundled.x_ub, *bundled.u_lim])
        corners = np.array(list(itertools.product(*zip(lo, hi))))
        z = torch.tensor(np.vstack([rng.uniform(lo, hi, (20000, len(lo))), corners]), requires_grad=True)
        n = bundled.state_dim
        xdot = twin.f(z[:, :n], z[:, n:])
        assert torch.equal(xdot, bundled.f(z[:, :n], z[:, n:]))
        jacobian = torch.stack([torch.autograd.grad(xdot[:, i].sum(), z, retain_graph=True)[0] for i in range(n)], 1)
        norms = torch.linalg.matrix_norm(jacobian, ord=2).detach().numpy()
        assert norms.max() <= twin.lipschitz_bound, name
        if twin.local_lipschitz is not None:
            points = z.detach().numpy()
            assert np.all(norms <= twin.local_lipschitz(points, points)), name
            centre, half = rng.uniform(lo, hi, (2000, len(lo))), rng.uniform(0, 0.2, (2000, len(lo))) * (hi - lo)
            box_lo, box_hi = np.maximum(lo, centre - half), np.minimum(hi, centre + half)
            inside = torch.tensor(rng.uniform(box_lo, box_hi), requires_grad=True)
            inner = twin.f(inside[:, :n], inside[:, n:])
            rows = [torch.autograd.grad(inner[:, i].sum(), inside, retain_graph=True)[0] for i in range(n)]
            inner_norms = torch.linalg.matrix_norm(torch.stack(rows, 1), ord=2).detach().numpy()
            assert np.all(inner_norms <= twin.local_lipschitz(box_lo, box_hi)), name


@functools.cache
def _regeneration_checks() -> dict[str, list[str]]:
    """scripts/regenerate_reports.py's ``CHECKS`` (the script loaded once)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("regenerate_reports", ROOT / "scripts" / "regenerate_reports.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script.CHECKS


def _regenerated_checks(folder: str) -> list[str] | None:
    """The checks scripts/regenerate_reports.py verifies a bundled folder with: local_data for a
    data-only one, those of its ``CHECKS`` for a system named there, else None (every check)."""
    return ["local_data"] if folder in DATA_ONLY else _regeneration_checks().get(folder.split("/")[0])


def _checks_argument(folder: str) -> list[str]:
    """``--checks`` of a bundled certificate's recomputation: the checks it was regenerated with
    (none: every check that applies)."""
    checks = _regenerated_checks(folder)
    return ["--checks", *checks] if checks else []


@pytest.mark.parametrize("folder", SYSTEMS + DATA_ONLY + TRAINED)
def test_a_bundled_certificate_holds_the_checks_it_was_regenerated_with(folder):
    document = json.loads((REPORTS / folder / "certificate.json").read_text())
    assert list(document["checks"]) == (_regenerated_checks(folder) or list(registry.names()))


def test_a_data_only_certificate_rests_on_a_stated_bound_and_the_data_alone():
    """A data-only model has its bundled model's weights, more data, and a system without formula."""
    for folder in DATA_ONLY:
        document = json.loads((REPORTS / folder / "certificate.json").read_text())
        name = folder.split("/")[0]
        assert list(document["checks"]) == ["local_data"] and not document["system"]["sound_bounds_of_f"]
        assert document["checks"]["local_data"]["status"] == "pass_under_assumptions"
        assert document["system"]["stated_lipschitz_bound"] is not None
        assert ":" in _system_argument(folder) and _system_argument(name) == name
        bundled = coils.load_model(REPORTS / name / "model.pt", name)
        data_only = coils.load_model(REPORTS / folder / "model.pt", name)
        weights, same = bundled.state_dict(), data_only.state_dict()
        assert list(weights) == list(same) and all(torch.equal(weights[key], same[key]) for key in weights)
        assert document["dataset"]["n"] >= json.loads((REPORTS / name / "certificate.json").read_text())["dataset"]["n"]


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
@pytest.mark.parametrize("name", SYSTEMS + DATA_ONLY + TRAINED)
def test_region_claims_survive_dense_sampling_and_simulation(name):
    """Also the data-only claims, under their stated bound (which the bundled formula satisfies)."""
    certificate, model = _bundled(*name.split("/"))
    model64 = model.double()
    system = model.system
    tested = 0
    for found in registry.region_checks():
        check = certificate.checks.get(found.name)
        if check is None or check.status not in ("pass", "pass_under_assumptions"):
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
    if certificate.claim.checks == ("stability",):  # the claim rests on the ellipsoid E alone
        tested += _ellipsoid_survives_simulation(certificate, model64)
    assert tested or (certificate.verdict != "pass" and name not in DATA_ONLY)


def _ellipsoid_survives_simulation(certificate: Certificate, model64) -> int:
    """True trajectories from 32 points on the boundary of the stability check's E (around the
    centre of its equilibrium box, whose side is 2e-6) stay in E (W within a relative 1e-3 of its
    level, for the box's rounding of x_e) and end nearer x_e (W halved) after 10 s."""
    check, system = certificate.checks["stability"], model64.system
    p, rho = np.asarray(check.details["lyapunov_matrix"]), certificate.value("stability", "ellipsoid_level")
    box = check.details["equilibrium_box"]
    centre = 0.5 * (np.asarray(box["lo"]) + np.asarray(box["hi"]))
    directions = np.random.default_rng(0).normal(size=(32, system.state_dim))
    directions *= np.sqrt(rho / np.einsum("bi,ij,bj->b", directions, p, directions))[:, None]
    paths = rollout(true_closed_loop(system, model64), centre + directions, 10.0, dt=0.025, bound=system.escape_box())
    offsets = paths.x - centre
    w = np.einsum("tbi,ij,tbj->tb", offsets, p, offsets)
    assert not paths.escaped.any() and (w <= rho * (1 + 1e-3)).all(), "a simulated trajectory leaves E"
    assert (w[-1] <= 0.5 * rho).all(), "a simulated trajectory from E's boundary does not approach x_e"
    return 1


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
            gate[Path(model).parent.relative_to("reports").as_posix()] = checks
    return gate


@pytest.mark.slow
@pytest.mark.parametrize("name", SYSTEMS + DATA_ONLY + TRAINED)
def test_bundled_certificate_is_reproduced_by_coils_verify_with_another_cpus_kernels(name, tmp_path):
    """The one recomputation of each bundled certificate in CI: a fresh coils-verify of the
    bundled model under :data:`OTHER_CPU` gives its certificate.json (timings aside) and its proof
    files byte for byte, and its exit code is 0 with the checks of reports/gate.txt passed where
    the model is gated. (Without canonical values every bound of Van der Pol's differed in its
    last digits under these kernels, and the proof's hash too.)"""
    out = tmp_path / "certificate.json"
    environment = {**os.environ, **OTHER_CPU}
    code = subprocess.run([sys.executable, "-m", "verify.commands._verify", f"reports/{name}/model.pt", "--system",
                           _system_argument(name), *_checks_argument(name), "--json", str(out), "--quiet"], cwd=ROOT,
                          env=environment, timeout=1800).returncode
    again, shipped = json.loads(out.read_text()), json.loads((REPORTS / name / "certificate.json").read_text())
    for document, folder in ((again, tmp_path), (shipped, REPORTS / name)):
        document.pop("timings")
        for spec in (document["system"]["spec"], document["system"].get("model_spec") or {}):
            if "path" in spec:  # a system file, named relative to the certificate
                spec["path"] = str((folder / spec["path"]).resolve())
    assert again == shipped
    proofs = sorted(p.name for p in tmp_path.glob("certificate.*.proof.*"))
    assert proofs == sorted(p.name for p in (REPORTS / name).glob("certificate.*.proof.*"))
    for proof in proofs:
        assert (tmp_path / proof).read_bytes() == (REPORTS / name / proof).read_bytes(), proof
    assert code == again["exit_code"]
    gated = _gate().get(name)
    if gated is not None:
        assert code == 0 and all(again["checks"][check]["status"] == "pass" for check in gated)
