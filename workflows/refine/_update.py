"""Update the model in a round: fine-tune every network, or reshape V alone (controller frozen)."""
from __future__ import annotations

import contextlib
import copy
from dataclasses import replace
from typing import Callable, ContextManager

from coils.closed_loop import closed_loop_metrics
from coils.config import TrainConfig
from coils.data import Dataset
from coils.reshape import ReshapeConfig, reshape_lyapunov
from coils.train import fit, residual_metrics
from workflows.refine._plan import RefineSettings, RoundPlan

#: ``progress(description, total, unit)``: a context manager that gives a callable advancing a
#: progress bar by one step (the command line passes tqdm's; the library shows nothing).
Progress = Callable[[str, int, str], ContextManager[Callable[[], None]]]


def no_progress(description: str, total: int, unit: str) -> ContextManager[Callable[[], None]]:
    return contextlib.nullcontext(lambda: None)


def update(model, plan: RoundPlan, dataset: Dataset, closed_loop: Dataset | None, train_config: TrainConfig,
           excluded_radius: float, settings: RefineSettings, index: int,
           progress: Progress = no_progress) -> tuple[object, dict]:
    """A copy of ``model`` fine-tuned (:func:`coils.train.fit`: eq. (11) and the liveness term on
    all data but a held-out tenth) or with V reshaped (:func:`coils.reshape.reshape_lyapunov` on
    the ``closed_loop`` samples), and its metrics; ``model`` itself with no change when the plan
    does neither."""
    if not (plan.reshape or plan.fine_tune):
        return model, {}
    model = copy.deepcopy(model)
    train_part, validation = dataset.split(train_config.val_fraction, train_config.seed + index)
    model.train()
    if plan.reshape:
        with progress(f"round {index}: reshaping V on {len(closed_loop)} closed-loop samples",
                      settings.reshape_steps, "step") as step:
            reshape_lyapunov(model, closed_loop, train_part, excluded_radius,
                             ReshapeConfig(steps=settings.reshape_steps, seed=settings.seed + index), step)
        compiled = False
    else:
        round_config = replace(train_config, seed=train_config.seed + index)
        with progress(f"round {index}: fine-tuning", round_config.epochs, "epoch") as step:
            compiled = fit(model, train_part, round_config, lambda epoch, epochs, loss: step()).compiled
    model.eval()
    return model, {"validation": residual_metrics(model, validation), "closed_loop": closed_loop_metrics(model),
                   "compiled": compiled}
