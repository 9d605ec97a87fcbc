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
   round reshapes once the grid check passes (fine-tuning all networks then changes the true
   closed loop and may break the certified decrease again), and also right after a fine-tuning
   round that left it failing, so that while it fails the rounds alternate (measured:
   bench/RESULTS.md). Half of a reshaping round's
   samples are closed-loop samples (``u = u*(x)`` exactly; the controller does not change, so
   they stay on its closed loop, and the pool is emptied when a fine-tuning round changes the
   controller): half uniform over X and half at log-uniform radii around the excluded ball
   (:func:`workflows.refine._collect.states_around_origin`), where V is small and its decrease hardest to keep;
3. **re-verify** with :func:`verify.certify_file` and the given verification settings
   on the round's model file, whose dataset record points at the round's samples, so
   ``coils-verify`` on any round's model reproduces its certificate. The refinement's own time
   budget is checked between rounds (a round in progress is finished).

Every round's model, certificate and samples added so far (``added.npz``; the model file's
dataset record names it relative to itself, beside the original dataset's record, so a round
directory can be moved as a whole) are written to ``round_K/`` and never overwritten;
``refine.json`` lists the rounds (every file named relative to the output directory) and the best
one (most required checks passed, then the
largest certified areas). Nothing is written with zero rounds.

With ``data_only`` the model is kept and the rounds only add data, for the local-data check
(:func:`workflows.refine._collect.collect_for_local_data`: on the closed loop, in the cells it
left open and at log-uniform radii around the excluded ball), until it passes with a level no
longer capped by cells that need data, or a budget is spent; each round's model file is the
same model with the data so far. With ``measure`` (a
system known only through measurements) the system's f is never called: the first round writes
the states and controls where data is needed (``round_1/needed_states.csv``, headed like a
dataset, lowest V first) and stops. The user measures xdot there and refines again with
``measured`` (the file with the xdot columns added): its samples are the first round's, the
round's model file records them, and with ``measure`` the second round writes the next states.
"""
from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from coils.checkpoint import load_checkpoint, rebase_dataset_record, save_checkpoint
from coils.config import TrainConfig
from coils.data import Dataset, label, load_dataset, save_dataset
from coils.errors import InputError
from coils.files import file_sha256
from coils.systems import System
from verify import certify_file
from verify import checks as registry
from verify._certify import resolve_dataset
from coils.systems import in_xu
from verify._settings import VerifySettings
from verify.certificate import Certificate
from workflows.refine._collect import collect, collect_for_local_data, whole_domain
from workflows.refine._plan import RefineSettings, finished, guiding_cells, guiding_checks, plan_round
from workflows.refine._record import describe, round_summary, score, verdict_over, write_needed_states, write_record
from workflows.refine._update import Progress, no_progress, update


def _measurements(path: str, system: System, log: Callable[[str], None]) -> Dataset:
    """The user's measurements (``--measured``), saying in one line how many lie outside X x U
    (kept in the data, but no check uses them)."""
    measured = load_dataset(path, system)
    outside = np.flatnonzero(~in_xu(system, measured.x, measured.u))
    if len(outside):
        log(f"warning: {len(outside)} of the {len(measured)} measurements in {path} lie outside X x U (the first: "
            f"row {outside[0]} of the data, counted from 0); no check uses them")
    return measured


def _input_certificate(certificate_path: str, model_path: str, required: Sequence[str]) -> Certificate:
    certificate = Certificate.read(certificate_path, claim_of=registry.claim_of)
    if certificate.model.get("sha256") != file_sha256(model_path):
        raise InputError(f"{certificate_path} is not a certificate of {model_path} (its model hash differs)")
    missing = [name for name in required if name not in certificate.checks]
    if missing:
        raise InputError(f"{certificate_path} has no result for the required checks {', '.join(missing)}")
    return certificate


def _own_verdict(certificate: Certificate, given_path: str | None, verify: Callable[[], Certificate],
                 required: Sequence[str]) -> str:
    """The verdict over ``required`` of checks this run computed: a certificate the user gave is
    only a hint of where to sample, so the model it is about is verified again."""
    return verdict_over(certificate if given_path is None else verify(), required).value


def _data_sources(checkpoint, source_dir: Path, data: str | None) -> tuple:
    """The dataset to start from, the record of its original part (relative to ``source_dir``)
    and the samples earlier refinements added (a refined model keeps one flat record: the
    original data plus every sample added)."""
    dataset, _ = resolve_dataset(checkpoint, data)
    recorded = dict(checkpoint.dataset)
    if data is not None:
        return dataset, {"kind": "file", "path": os.path.relpath(Path(data).resolve(), source_dir),
                         "digest": dataset.digest, "n": len(dataset)}, None
    if recorded.get("kind") == "refined":
        return dataset, dict(recorded["base"]), load_dataset(source_dir / recorded["added"], checkpoint.model.system)
    return dataset, recorded, None


@dataclass
class _Rounds:
    """A refinement in progress: what every round reads (``verify(path)`` certifies a model
    file; ``here(path)`` names a file relative to the output directory) and what carries over
    from round to round (the data so far, the samples added, the best round, the closed-loop
    samples of the current controller, whether the last round fine-tuned)."""

    settings: RefineSettings
    required: list[str]
    system: System
    excluded_radius: float
    train_config: TrainConfig
    rng: np.random.Generator
    source_dir: Path
    base_record: dict
    verify: Callable[[str], Certificate]
    here: Callable[[Any], str]
    progress: Progress
    dataset: Dataset
    added: Dataset | None
    best: dict
    closed_loop: Dataset | None = None  # samples with u = u*(x) of the current controller, for reshaping V
    previous_fine_tuned: bool = False
    measured: Dataset | None = None  # the user's measurements, added by the first round instead of new samples


def refine(model_path: str, out_dir: str | Path, *, system: str | None = None, data: str | None = None,
           measured: str | None = None, certificate_path: str | None = None, required: Sequence[str] | None = None,
           settings: RefineSettings = RefineSettings(), verify_settings: VerifySettings = VerifySettings(),
           log: Callable[[str], None] = print, progress: Progress = no_progress,
           show_progress: bool = False) -> dict:
    """Refine the model of ``model_path`` round by round (module docstring); returns ``refine.json``'s dict,
    whose ``verdict`` is that of the best round's model verified in this run (never taken from the
    certificate given).

    ``measured``: a data file of the user's measurements (x, u, xdot) that the first round adds
    to the data instead of sampling (then, with ``measure``, the next round writes the states to
    measure next). ``required`` defaults to every guiding check. ``log`` receives one line per round;
    ``progress`` makes the fine-tuning and reshaping progress bars; ``show_progress`` shows
    verification's.
    """
    start = time.perf_counter()
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise InputError(f"{out_dir} exists and is not an empty directory; refinement never overwrites")
    required = list(guiding_checks() if required is None else required)
    checkpoint = load_checkpoint(model_path, system)
    model_system = checkpoint.model.system
    if not (model_system.simulates or settings.measure):
        raise InputError(f"system {model_system.name} is known only through its data: refine with --measure (the "
                         "states to measure are written) and --measured FILE (your measurements)")
    if measured is not None and not (settings.data_only and settings.rounds > 0):
        raise InputError("--measured needs --data-only and at least one round: measurements are added to the data, "
                         "the model is kept")
    measurements = None if measured is None else _measurements(measured, model_system, log)
    source_dir = Path(model_path).resolve().parent  # base_record's relative paths start here
    dataset, base_record, added = _data_sources(checkpoint, source_dir, data)
    verify = lambda path, data=None: certify_file(path, system=system, data=data, settings=verify_settings,
                                                  checks=required, show_progress=show_progress)
    if certificate_path is not None:
        certificate = _input_certificate(certificate_path, model_path, required)
    else:
        certificate = verify(model_path, data)
    here = lambda path: os.path.relpath(Path(path).resolve(), out_dir.resolve())  # refine.json names files from OUT
    history = [{"round": 0, "model": here(model_path), "certificate": certificate_path and here(certificate_path),
                "samples_added": 0, "samples_total": len(dataset), "fine_tuned": False,
                "seconds": time.perf_counter() - start, **round_summary(certificate, required)}]
    log(describe(0, history[0], 0, len(dataset), history[0]["seconds"]))
    result = {"source_model": history[0]["model"], "required": required, "settings": asdict(settings),
              "verify_settings": asdict(verify_settings), "rounds": history, "best_round": 0,
              "data_needed": None}
    if settings.rounds == 0 or (measurements is None and finished(certificate, required, settings)):
        result["verdict"] = _own_verdict(certificate, certificate_path, lambda: verify(model_path, data), required)
        return result
    out_dir.mkdir(parents=True, exist_ok=True)
    if certificate_path is None:  # keep the certificate computed for the input model too
        (out_dir / "round_0").mkdir()
        history[0]["certificate"] = here(certificate.write(out_dir / "round_0" / "certificate.json"))
    rounds = _Rounds(
        settings=settings, required=required, system=model_system,
        excluded_radius=verify_settings.excluded_fraction * model_system.half_width,
        train_config=replace(checkpoint.train_config or TrainConfig(), warm_start_steps=0, epochs=settings.epochs,
                             lr=settings.lr),
        rng=np.random.default_rng([settings.seed, len(dataset) + (0 if measurements is None else len(measurements))]),
        source_dir=source_dir, base_record=base_record, verify=verify, here=here, progress=progress,
        dataset=dataset, added=added, measured=measurements,
        best={"score": score(certificate, required), "model": checkpoint.model, "certificate": certificate,
              "path": history[0]["model"], "metrics": dict(checkpoint.metrics)})
    for index in range(1, settings.rounds + 1):
        if time.perf_counter() - start >= settings.budget_seconds:
            log(f"time budget of {settings.budget_seconds:.0f} s spent before round {index}")
            break
        if not _round(rounds, index, out_dir / f"round_{index}", result, log):
            break
    if result["data_needed"]:  # only the user can measure there: nothing more is established
        result["verdict"] = "inconclusive"
    else:
        own = rounds.best["certificate"] if result["best_round"] else certificate
        result["verdict"] = _own_verdict(own, None if result["best_round"] else certificate_path,
                                         lambda: verify(model_path, data), required)
    result["seconds"] = time.perf_counter() - start
    write_record(out_dir / "refine.json", result)
    return result


def _round(rounds: _Rounds, index: int, round_dir: Path, result: dict, log: Callable[[str], None]) -> bool:
    """Round ``index``: plan, collect, update, record (into ``result``); whether another round
    may follow (not once its states are for the user to measure, nor once it finished)."""
    round_start = time.perf_counter()
    round_dir.mkdir()
    plan = plan_round(rounds.best["certificate"], rounds.required, rounds.previous_fine_tuned, rounds.settings)
    rounds.previous_fine_tuned = plan.fine_tune
    if rounds.measured is not None:  # the user's measurements stand in for the round's samples
        new, rounds.measured = rounds.measured, None
        states, controls = new.x, new.u
    else:
        states, controls = _collect(rounds, plan)
        if rounds.settings.measure:
            path = round_dir / "needed_states.csv"
            write_needed_states(path, states, controls, rounds.best["model"])
            log(f"the states where data is needed are in {path}; measure xdot there (columns xdot0, ...), then "
                "add them with --measured FILE, refining the best model so far")
            result["data_needed"] = rounds.here(path)
            return False
        new = label(rounds.system, states, controls, f"refine(round={index})")
    rounds.added = new if rounds.added is None else rounds.added.concat(new)
    rounds.dataset = rounds.dataset.concat(new)
    save_dataset(round_dir / "added.npz", rounds.added)
    model, metrics = _update(rounds, plan, new, index, round_dir / "model.pt", len(states))
    certificate = rounds.verify(str(round_dir / "model.pt"))
    round_certificate = certificate.write(round_dir / "certificate.json")
    record = {"round": index, "model": rounds.here(round_dir / "model.pt"),
              "certificate": rounds.here(round_certificate),
              "samples_added": len(states), "samples_total": len(rounds.dataset), "fine_tuned": plan.fine_tune,
              "reshaped": plan.reshape, "seconds": time.perf_counter() - round_start,
              **round_summary(certificate, rounds.required)}
    result["rounds"].append(record)
    log(describe(index, record, len(states), len(rounds.dataset), record["seconds"]))
    round_score = score(certificate, rounds.required)
    # data only: same weights, more data, so a tie goes to the later round (the next is planned from it)
    if round_score > rounds.best["score"] or (rounds.settings.data_only and round_score == rounds.best["score"]):
        rounds.best = {"score": round_score, "model": model, "certificate": certificate,
                       "path": record["model"], "metrics": metrics}
        result["best_round"] = index
    return not finished(certificate, rounds.required, rounds.settings)


def _collect(rounds: _Rounds, plan) -> tuple[np.ndarray, np.ndarray]:
    """The states and controls of a round, in the cells the best certificate left failing or open
    (all of X where a failed check listed none); for the local-data check, none at a state the
    data hold already. The generator is seeded by the seed and the number of samples at the
    start, so that a loop continued from a round's model draws new states."""
    cells = guiding_cells(rounds.best["certificate"], rounds.required)
    if not len(cells):  # a failed check listed no cell: sample all of X
        cells = whole_domain(rounds.system)
    if rounds.settings.data_only:
        states, controls = collect_for_local_data(cells, rounds.best["model"], rounds.excluded_radius, rounds.settings,
                                                  rounds.rng)
        distance, _ = cKDTree(rounds.dataset.x).query(states)
        new = distance > 0  # a state sampled (or measured) already, on the same closed loop, adds nothing
        return states[new], controls[new]
    return collect(plan, cells, rounds.best["model"], rounds.excluded_radius, rounds.settings, rounds.rng)


def _update(rounds: _Rounds, plan, new: Dataset, index: int, round_model: Path, samples_added: int) -> tuple[Any, dict]:
    """The round's model (fine-tuned, reshaped or kept) and its metrics, saved to ``round_model``
    with a dataset record of the original data and the samples added so far."""
    if plan.reshape:
        loop_samples = new.subset(np.arange(len(new) - plan.on_loop, len(new)), "closed loop")
        rounds.closed_loop = loop_samples if rounds.closed_loop is None else rounds.closed_loop.concat(loop_samples)
    elif plan.fine_tune:
        rounds.closed_loop = None  # the controller changes: earlier closed-loop samples are off its loop
    model, metrics = update(rounds.best["model"], plan, rounds.dataset, rounds.closed_loop, rounds.train_config,
                            rounds.excluded_radius, rounds.settings, index, rounds.progress)
    metrics = metrics or dict(rounds.best["metrics"])
    metrics["refinement"] = {"round": index, "parent": rounds.best["path"], "samples_added": samples_added,
                             "fine_tuned": plan.fine_tune, "reshaped": plan.reshape}
    save_checkpoint(round_model, model, train_config=rounds.train_config, metrics=metrics,
                    dataset={"kind": "refined",
                             "base": rebase_dataset_record(rounds.base_record, rounds.source_dir, round_model.parent),
                             "added": "added.npz", "digest": rounds.dataset.digest, "n": len(rounds.dataset)})
    return model, metrics
