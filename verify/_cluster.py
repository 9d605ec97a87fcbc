"""Checks as tasks on a Dask cluster (``dask.distributed``): a LocalCluster on this machine's
cores by default, or an existing cluster by its scheduler's address.

Each check is one task. A worker rebuilds the model from its payload and the system from its
spec, checks both against the caller's (system record, SHA-256 of the weights), and runs the
check single-threaded; every check is deterministic, so the certificate is the one a single
process writes, whatever the number of workers (timings aside). Tasks are submitted longest
first (the registry's ``cost``), so that the cluster's scheduler balances them over the workers
as they free up. A worker lost while it runs a check (or a task cancelled) makes that check
inconclusive, never a pass; the time budget is the caller's.
"""
from __future__ import annotations

import contextlib
import logging
import time
from typing import Any, Callable, Iterator, Mapping, Sequence

from coils.checkpoint import model_from_payload
from coils.commandline import single_threaded
from coils.data import Dataset
from coils.errors import InputError
from coils.systems import System, get_system
from verify import checks as registry
from verify._execution import context_for, run_checks, weights_sha256
from verify._settings import VerifySettings
from verify.certificate import Check, system_record

#: The environment of the local cluster's workers: one thread for BLAS, as here, and not Dask's
#: default ``MALLOC_TRIM_THRESHOLD_=65536``, which returns freed memory to the system at once and
#: so fixes glibc's mmap threshold: the checks' many large numpy temporaries were then mapped and
#: faulted in afresh each time, and the theorem2 check of the bundled Van der Pol model (small
#: settings) took 54 s on a worker against 19 s without it (measured, one worker, one check).
WORKER_ENVIRONMENT = {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1}

#: Without a dashboard the scheduler still serves its health and metrics routes over HTTP, by
#: default on port 8787, where a second local cluster (two coils-verify at once) made Dask warn
#: on stderr that the port is in use: a free port instead.
SCHEDULER_HTTP = {"dashboard_address": ":0"}

#: Seconds to wait for the scheduler given by its address.
CONNECT_SECONDS = 30

#: Usual seconds of checks (the sum of their registered costs) from which a local cluster pays
#: for its start: its worker processes import torch and rebuild the system, 2-4 s on 2 cores
#: before the first check runs. Cheaper sets (the model and stability checks: 5 s) run here.
LOCAL_CLUSTER_PAYS_FROM = 10.0

#: The checks that a fresh process knows (registered when :mod:`verify.checks` is imported):
#: only these may run on a worker.
IMPORTED_CHECKS = registry.names()


def rebuildable(system: System) -> bool:
    """Whether a fresh process rebuilds exactly this system from its spec (a user's variant of a
    bundled system keeps the bundled spec, and must stay in this process)."""
    if dict(system.spec).get("kind") not in ("bundled", "file"):
        return False
    try:
        return system_record(get_system(dict(system.spec))) == system_record(system)
    except InputError:
        return False


def remote_checks(checks: Sequence[str], system: System, workers: int, scheduler: str | None) -> list[str]:
    """The checks that run on the cluster, longest first: none with one worker and no scheduler
    address, nor where a fresh process cannot rebuild the system, nor (without a scheduler) where
    the checks' usual seconds sum to less than :data:`LOCAL_CLUSTER_PAYS_FROM`; else every
    imported check."""
    if (workers < 2 and scheduler is None) or not rebuildable(system):
        return []
    remote = [name for name in checks if name in IMPORTED_CHECKS]
    if scheduler is None and sum(registry.definition(name).cost for name in remote) < LOCAL_CLUSTER_PAYS_FROM:
        return []
    return sorted(remote, key=lambda name: -registry.definition(name).cost)


@contextlib.contextmanager
def cluster_client(workers: int, scheduler: str | None) -> Iterator[Any]:
    """A ``distributed.Client``: of the cluster at ``scheduler``, else of a LocalCluster of
    ``workers`` single-threaded worker processes (closed on exit)."""
    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_SECONDS)
        except (OSError, TimeoutError) as exc:
            raise InputError(f"no Dask scheduler answers at {scheduler} ({type(exc).__name__})") from None
        with client:
            yield client
        return
    with dask.config.set({"distributed.nanny.pre-spawn-environ": WORKER_ENVIRONMENT}), \
            LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                         scheduler_kwargs=SCHEDULER_HTTP, silence_logs=logging.ERROR) as cluster, \
            Client(cluster) as client:
        yield client


def run_on_worker(payload: dict, system_spec: Mapping[str, str], expected_system: Mapping[str, Any],
                  expected_weights: str, dataset: Dataset | None, name: str, r: float,
                  settings: VerifySettings, seconds_left: float, topic: str) -> Check:
    """A task: the same model rebuilt from its payload (its system and weights checked against
    the caller's), then the check ``name``, whose stages are sent to the caller as events of
    ``topic`` (:func:`follow_stages`)."""
    from distributed import get_worker

    deadline = time.monotonic() + seconds_left
    single_threaded()  # as the caller's command line: one thread for torch and BLAS
    model = model_from_payload(payload, get_system(system_spec))
    if system_record(model.system) != expected_system or weights_sha256(model) != expected_weights:
        raise RuntimeError("a worker rebuilt another system or other weights than the caller's")
    worker = get_worker()
    context = context_for(model, model.system, dataset, r, settings, deadline,
                          lambda stage: worker.log_event(topic, {"check": name, "stage": stage}))
    return run_checks(context, [name])[name]


def follow_stages(client: Any, topic: str, show: Callable[[str, str], None]) -> None:
    """Call ``show(check, stage)`` for every stage a check on the cluster reports (Dask's
    structured events: ``Worker.log_event``, ``Client.subscribe_topic``)."""
    client.subscribe_topic(topic, lambda event: show(event[1]["check"], event[1]["stage"]))


def as_completed(futures: list) -> Iterator[Any]:
    """The futures in the order they finish (none: nothing to wait for)."""
    if not futures:
        return iter(())
    from distributed import as_completed as finished

    return iter(finished(futures))


def lost(name: str, exc: BaseException) -> Check:
    """The inconclusive result of a check whose worker was lost or whose task was cancelled."""
    reason = " ".join(str(exc).split()) or type(exc).__name__
    return Check(name, "inconclusive", {}, f"the worker running the check was lost or its task cancelled "
                 f"({type(exc).__name__}: {reason}); nothing is established by it", {}, 0.0)


def worker_failures() -> tuple[type[BaseException], ...]:
    """The exceptions by which a task reports a lost worker or a cancelled task (not a check's own error)."""
    from concurrent.futures import CancelledError

    from distributed import KilledWorker
    from distributed.comm import CommClosedError

    return KilledWorker, CommClosedError, CancelledError, TimeoutError
