"""Certificate-guided refinement: sample where a certificate failed, fine-tune, re-verify, repeat.

A verifier can only certify what training made true. Where the true decrease of V fails, the
closed-loop residual ``||f - f*||(x, u*(x))`` is at least ``alpha V / ||gradV||`` (see
:mod:`coils.closed_loop`), and where the local-data check stays open the samples are too far
from the closed loop ``(x, u*(x))`` for Theorem 2's pointwise bound. Both are cured by data on
the closed loop in exactly those cells, which a certificate lists (``failing_cells`` and
``unknown_cells``: the grid check's lowest V first, the local-data check's largest first).

One round, from the best model so far and all data so far:

1. **collect**: ``samples_per_round`` states in the listed cells of the failed required checks
   (half spread by cell area, half shared equally among the cells, so that the small cells
   near the origin, where decrease is hardest, get their share), each with
   ``u = u*(x) + N(0, (control_jitter u_lim)^2)`` clipped to U, labelled by the system's f;
2. **fine-tune** (the grid check, if required, has not passed): ``epochs`` epochs of
   the model's training objective (eq. (11) and the liveness term, :func:`coils.train.fit`) on
   all data but a held-out tenth, at learning rate ``lr``, without warm start; or **reshape V**
   (:func:`coils.reshape.reshape_lyapunov`, ``reshape_steps`` steps; 0 keeps the model and only
   adds data): g_V alone is fine-tuned, controller and nominal model frozen, to enlarge the
   largest sublevel set of V inside X while keeping the decrease on closed-loop samples. A
   round reshapes once the grid check passes (fine-tuning all networks then breaks the
   certified decrease again: measured on the bundled pendulum in every one of five rounds), and
   also right after a fine-tuning round that left it failing, so that while it fails the rounds
   alternate. The pendulum trained by the current code is the case: five fine-tuning rounds
   each left a refuted region of about 0.01 x 0.01 just outside the excluded ball (V there below
   its maximum on the ball), which one reshaping round removed. Half of a reshaping round's
   samples are closed-loop samples (``u = u*(x)`` exactly; the controller does not change, so
   they stay on its closed loop, and the pool is emptied when a fine-tuning round changes the
   controller): half uniform over X and half at log-uniform radii around the excluded ball
   (:func:`states_around_origin`), where V is small and its decrease hardest to keep;
3. **re-verify** with :func:`verify._certify.run_verification` and the given verification settings
   on the round's model file, whose dataset record points at the round's samples, so
   ``coils-verify`` on any round's model reproduces its certificate. The refinement's own time
   budget is checked between rounds (a round in progress is finished).

Every round's model, certificate and samples added so far (``added.npz``; the model file's
dataset record names it relative to itself, beside the original dataset's record, so a round
directory can be moved as a whole) are written to ``round_K/`` and never overwritten;
``refine.json`` lists the rounds and the best one (most required checks passed, then the
largest certified areas). Nothing is written with zero rounds. With ``data_only`` (a system
known only through measurements) the system's f is never called: the first round writes the
states and controls where data is needed (``round_1/needed_states.csv``) and stops.
"""
from __future__ import annotations

import copy
import json
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from coils.checkpoint import load_checkpoint, save_checkpoint
from coils.closed_loop import closed_loop_metrics
from coils.config import TrainConfig
from coils.data import label, load_dataset, save_dataset
from coils.errors import InputError
from coils.reshape import ReshapeConfig, reshape_lyapunov
from coils.systems import System
from coils.train import fit, residual_metrics
from verify.certificate._certificate import AREA_TERMS, file_sha256, json_safe, read_certificate, write_certificate
from verify._certify import resolve_dataset, run_verification
from verify._settings import VerifySettings

#: Checks whose failed cells guide the sampling.
GUIDING_CHECKS = ("grid", "local_data")


@dataclass(frozen=True)
class RefineSettings:
    """Budgets of :func:`refine` (recorded in ``refine.json``)."""

    rounds: int = 5
    samples_per_round: int = 20_000
    epochs: int = 3
    lr: float = 1e-3
    control_jitter: float = 0.02
    budget_seconds: float = 900.0
    seed: int = 0
    data_only: bool = False
    reshape_steps: int = ReshapeConfig().steps

    def __post_init__(self) -> None:
        if self.rounds < 0 or self.samples_per_round < 2 or self.epochs < 1 or self.reshape_steps < 0:
            raise InputError("rounds and reshaping steps must be >= 0, samples per round >= 2 and epochs >= 1")
        if not (self.lr > 0 and self.control_jitter >= 0 and self.budget_seconds > 0):
            raise InputError("lr and the time budget must be positive, the control jitter >= 0")


def guiding_cells(certificate: dict, required: Sequence[str]) -> np.ndarray:
    """Boxes ``[*lo, *hi]`` listed as failing or unproven by the failed required guiding checks."""
    rows = []
    for name in required:
        check = certificate["checks"].get(name, {})
        if name in GUIDING_CHECKS and check.get("status") != "pass":
            details = check.get("details", {}) or {}
            rows += list(details.get("failing_cells") or []) + list(details.get("unknown_cells") or [])
    return np.asarray(rows, dtype=np.float64)


def states_in_cells(cells: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` states uniform in the boxes: half chosen by box area, half equally per box."""
    dim = cells.shape[1] // 2
    lo, hi = cells[:, :dim], cells[:, dim:]
    area = np.prod(hi - lo, axis=1)
    by_area = rng.choice(len(cells), size=n // 2, p=area / area.sum())
    equal = rng.integers(0, len(cells), size=n - n // 2)
    box = np.concatenate([by_area, equal])
    return lo[box] + rng.uniform(size=(n, dim)) * (hi[box] - lo[box])


def states_around_origin(system: System, inner_radius: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` states at radii log-uniform between ``inner_radius`` and X's largest half-width, in
    uniformly random directions, clipped to X: as many samples in every ring ``[r, 2r]`` around
    the excluded ball, where V and its decrease are smallest, as in the outermost one."""
    directions = rng.normal(size=(n, system.state_dim))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = np.exp(rng.uniform(np.log(inner_radius), np.log(system.half_width), size=(n, 1)))
    return np.clip(radii * directions, system.x_lb, system.x_ub)


@torch.no_grad()
def closed_loop_controls(model, states: np.ndarray, jitter: float, rng: np.random.Generator) -> np.ndarray:
    """``u*(x) + N(0, (jitter u_lim)^2)``, clipped to U, at each state."""
    limit = np.asarray(model.system.u_lim)
    u = copy.deepcopy(model).double().u_star(torch.as_tensor(states)).numpy()
    return np.clip(u + rng.normal(size=u.shape) * jitter * limit, -limit, limit)


def round_summary(certificate: dict) -> dict:
    """Status and certified areas of a certificate's guiding checks (what each round prints)."""
    checks = certificate["checks"]
    summary = {"verdict": certificate["verdict"]}
    for name, term in AREA_TERMS.items():
        if name in checks:
            summary[name] = {"status": checks[name]["status"], term: checks[name]["terms"][term]["value"]}
    return summary


def _score(certificate: dict, required: Sequence[str]) -> tuple:
    passed = sum(certificate["checks"][name]["status"] == "pass" for name in required)
    summary = round_summary(certificate)
    return (passed, *((summary.get(name) or {}).get(term) or 0.0 for name, term in AREA_TERMS.items()))


def _describe(index: int, summary: dict, added: int, total: int, seconds: float) -> str:
    parts = [f"round {index}: verdict {summary['verdict']}"]
    for name, term in AREA_TERMS.items():
        if name in summary:
            parts.append(f"{name} {summary[name]['status']} {100 * summary[name][term]:.1f}% of X")
    parts.append(f"+{added} samples ({total} in all), {seconds:.0f} s")
    return ", ".join(parts)


def _check_certificate(certificate_path: str, model_path: str, required: Sequence[str]) -> dict:
    try:
        certificate = read_certificate(certificate_path)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if certificate.get("model", {}).get("sha256") != file_sha256(model_path):
        raise InputError(f"{certificate_path} is not a certificate of {model_path} (its model hash differs)")
    missing = [name for name in required if name not in certificate.get("checks", {})]
    if missing:
        raise InputError(f"{certificate_path} has no result for the required checks {', '.join(missing)}")
    return certificate


def _write_needed_states(path: Path, states: np.ndarray, controls: np.ndarray, system: System) -> None:
    names = [*system.state_names, *(f"u{i + 1}" for i in range(system.control_dim))]
    np.savetxt(path, np.hstack([states, controls]), delimiter=",", header=",".join(names), comments="")


def refine(model_path: str, out_dir: str | Path, *, system: str | None = None, data: str | None = None,
           certificate_path: str | None = None, required: Sequence[str] = GUIDING_CHECKS,
           settings: RefineSettings = RefineSettings(), verify_settings: VerifySettings = VerifySettings(),
           log: Callable[[str], None] = print, show_progress: bool = False) -> dict:
    """Refine the model of ``model_path`` round by round (module docstring); returns ``refine.json``'s dict.

    ``log`` receives one line per round; ``show_progress`` shows progress bars on stderr.
    """
    start = time.perf_counter()
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise InputError(f"{out_dir} exists and is not an empty directory; refinement never overwrites")
    required = list(required)
    checkpoint = load_checkpoint(model_path, system)
    system_obj = checkpoint.model.system
    dataset, source = resolve_dataset(checkpoint, data)
    recorded = dict(checkpoint.dataset)
    if data is not None:
        base_record, added = {"kind": "file", "path": source["path"], "digest": dataset.digest, "n": len(dataset)}, None
    elif recorded.get("kind") == "refined":  # a refined model: keep one flat record, original data + all samples added
        base_record = dict(recorded["base"])
        added = load_dataset(Path(model_path).resolve().parent / recorded["added"], system_obj)
    else:
        base_record, added = recorded, None
    if certificate_path is not None:
        certificate = _check_certificate(certificate_path, model_path, required)
    else:
        certificate = run_verification(model_path, system=system, data=data, settings=verify_settings,
                                       checks=required, show_progress=show_progress)
    history = [{"round": 0, "model": str(Path(model_path).resolve()), "certificate": certificate_path,
                "samples_added": 0, "samples_total": len(dataset), "fine_tuned": False,
                "seconds": time.perf_counter() - start, **round_summary(certificate)}]
    log(_describe(0, history[0], 0, len(dataset), history[0]["seconds"]))
    result = {"source_model": history[0]["model"], "required": required, "settings": asdict(settings),
              "verify_settings": asdict(verify_settings), "rounds": history, "best_round": 0,
              "data_needed": None}
    if settings.rounds == 0 or certificate["verdict"] == "pass":
        return result
    out_dir.mkdir(parents=True, exist_ok=True)
    if certificate_path is None:  # keep the certificate computed for the input model too
        (out_dir / "round_0").mkdir()
        write_certificate(out_dir / "round_0" / "certificate.json", certificate)
        history[0]["certificate"] = str((out_dir / "round_0" / "certificate.json").resolve())
    rng = np.random.default_rng(settings.seed)
    best = {"score": _score(certificate, required), "model": checkpoint.model, "certificate": certificate,
            "path": history[0]["model"], "metrics": dict(checkpoint.metrics)}
    train_config = replace(checkpoint.train_config or TrainConfig(), warm_start_steps=0,
                           epochs=settings.epochs, lr=settings.lr)
    closed_loop = None  # samples with u = u*(x) of the current controller, for reshaping V
    previous_fine_tuned = False
    excluded_radius = verify_settings.excluded_fraction * system_obj.half_width
    whole_domain = np.asarray([[*system_obj.x_lb, *system_obj.x_ub]], dtype=np.float64)
    for index in range(1, settings.rounds + 1):
        if time.perf_counter() - start >= settings.budget_seconds:
            log(f"time budget of {settings.budget_seconds:.0f} s spent before round {index}")
            break
        round_start = time.perf_counter()
        round_dir = out_dir / f"round_{index}"
        round_dir.mkdir()
        grid_certified = "grid" in required and best["certificate"]["checks"]["grid"]["status"] == "pass"
        reshape = (settings.reshape_steps > 0 and not settings.data_only
                   and (grid_certified or (previous_fine_tuned and "grid" in required)))
        fine_tune = not grid_certified and not reshape
        cells = guiding_cells(best["certificate"], required)
        if not len(cells):  # a failed check listed no cell: sample all of X
            cells = whole_domain
        on_loop = settings.samples_per_round // 2 if reshape else 0
        states = states_in_cells(cells, settings.samples_per_round - on_loop, rng)
        controls = closed_loop_controls(best["model"], states, settings.control_jitter, rng)
        if reshape:
            loop_states = np.concatenate([states_in_cells(whole_domain, on_loop - on_loop // 2, rng),
                                          states_around_origin(system_obj, excluded_radius, on_loop // 2, rng)])
            states = np.concatenate([states, loop_states])
            controls = np.concatenate([controls, closed_loop_controls(best["model"], loop_states, 0.0, rng)])
        previous_fine_tuned = fine_tune
        if settings.data_only:
            path = round_dir / "needed_states.csv"
            _write_needed_states(path, states, controls, system_obj)
            log(f"the states where data is needed are in {path}; measure xdot there, add the samples "
                "to the data and refine again with --data")
            result["data_needed"] = str(path)
            break
        new = label(system_obj, states, controls, f"refine(round={index})")
        added = new if added is None else added.concat(new)
        dataset = dataset.concat(new)
        save_dataset(round_dir / "added.npz", added)
        model, metrics = copy.deepcopy(best["model"]), dict(best["metrics"])
        if reshape or fine_tune:
            train_part, validation = dataset.split(train_config.val_fraction, train_config.seed + index)
            model.train()
            if reshape:
                loop_samples = new.subset(np.arange(len(new) - on_loop, len(new)), "closed loop")
                closed_loop = loop_samples if closed_loop is None else closed_loop.concat(loop_samples)
                with tqdm(total=settings.reshape_steps, desc=f"round {index}: reshaping V on {len(closed_loop)} "
                          "closed-loop samples", unit="step", file=sys.stderr, disable=not show_progress) as bar:
                    reshape_lyapunov(model, closed_loop, train_part, excluded_radius,
                                     ReshapeConfig(steps=settings.reshape_steps, seed=settings.seed + index),
                                     lambda: bar.update(1))
                compiled = False
            else:
                closed_loop = None  # the controller changes: earlier closed-loop samples are off its loop
                round_config = replace(train_config, seed=train_config.seed + index)
                with tqdm(total=round_config.epochs, desc=f"round {index}: fine-tuning", unit="epoch",
                          file=sys.stderr, disable=not show_progress) as bar:
                    compiled = fit(model, train_part, round_config, lambda epoch, epochs, loss: bar.update(1)).compiled
            model.eval()
            metrics = {"validation": residual_metrics(model, validation),
                       "closed_loop": closed_loop_metrics(model), "compiled": compiled}
        metrics["refinement"] = {"round": index, "parent": best["path"], "samples_added": len(states),
                                 "fine_tuned": fine_tune, "reshaped": reshape}
        round_model = round_dir / "model.pt"
        save_checkpoint(round_model, model, train_config=train_config, metrics=metrics,
                        dataset={"kind": "refined", "base": base_record, "added": "added.npz",
                                 "digest": dataset.digest, "n": len(dataset)})
        certificate = run_verification(str(round_model), system=system, settings=verify_settings, checks=required,
                                       show_progress=show_progress)
        round_certificate = round_dir / "certificate.json"
        write_certificate(round_certificate, certificate)
        record = {"round": index, "model": str(round_model.resolve()), "certificate": str(round_certificate.resolve()),
                  "samples_added": len(states), "samples_total": len(dataset), "fine_tuned": fine_tune,
                  "reshaped": reshape, "seconds": time.perf_counter() - round_start, **round_summary(certificate)}
        history.append(record)
        log(_describe(index, record, len(states), len(dataset), record["seconds"]))
        if _score(certificate, required) > best["score"]:
            best = {"score": _score(certificate, required), "model": model, "certificate": certificate,
                    "path": record["model"], "metrics": metrics}
            result["best_round"] = index
        if certificate["verdict"] == "pass":
            break
    result["seconds"] = time.perf_counter() - start
    (out_dir / "refine.json").write_text(json.dumps(json_safe(result), indent=2, allow_nan=False) + "\n")
    return result
