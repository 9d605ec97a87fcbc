"""Cells of a check as tasks on the Dask cluster that runs the check (``dask.distributed``).

A check that runs as a task on a worker (:mod:`verify._cluster`) classifies each refinement
round of its cells (:func:`verify.bounds._cells.check_cells`) chunk by chunk on the whole
cluster: :func:`cell_pool` gives it a client of that cluster (the check's task secedes from its
worker's thread pool while it waits). The chunks are those a single process evaluates, so the
bounds, the partition and the certificate are the same whatever the number of workers. A chunk
that the cluster cannot complete (its workers lost: ``KilledWorker``) fails the round, and so the
check: it is then inconclusive, never a pass.
Each worker rebuilds the system from its spec once and checks it against the caller's record.
"""
from __future__ import annotations

import contextlib
import functools
import json
from typing import Any, Iterator, Mapping

import numpy as np

from coils.systems import System, get_system
from verify.arithmetic._extract import ModelSpec
from verify.bounds._cells import chunks, classify_chunk, classify_closed_loop, closed_loop_enclosure
from verify.certificate import system_record


@functools.lru_cache(maxsize=8)
def _system_from(spec_text: str) -> System:
    return get_system(json.loads(spec_text))


def classify_task(shared: tuple[ModelSpec, Mapping[str, str], Mapping[str, Any]], lo: np.ndarray, hi: np.ndarray,
                  excluded_radius: float):
    """A task: one chunk of cells classified (:func:`verify.bounds._cells.classify_chunk`)."""
    spec, system_spec, expected = shared
    system = _system_from(json.dumps(dict(system_spec), sort_keys=True))
    if system_record(system) != expected:
        raise RuntimeError("a worker rebuilt another system than the caller's")
    return classify_chunk(closed_loop_enclosure(spec, system), lo, hi, excluded_radius)


class CellPool:
    """Classifies chunks of cells on a cluster (:func:`cell_pool`)."""

    def __init__(self, client: Any) -> None:
        self._client = client
        self._shared: tuple[ModelSpec, Any] | None = None

    def classify(self, spec: ModelSpec, system: System, lo: np.ndarray, hi: np.ndarray, excluded_radius: float,
                 batch: int):
        """:func:`verify.bounds._cells.classify_closed_loop` of the cells, one task per chunk
        (:func:`verify.bounds._cells.chunks`; a single chunk runs here: a task would only add its
        latency). The chunks are equal and dealt to the workers in turn, as loose restrictions (a
        lost or busy worker's chunk runs elsewhere): left to the scheduler, 8 chunks sometimes went
        6 to one of two workers (``bench/RESULTS.md``)."""
        parts = chunks(len(lo), batch, lo.shape[1])
        if len(parts) <= 1:
            return classify_closed_loop(spec, system, lo, hi, excluded_radius, batch)
        if self._shared is None or self._shared[0] is not spec:  # the model and system, sent once
            self._shared = spec, self._client.scatter((spec, dict(system.spec), system_record(system)),
                                                      broadcast=True, hash=False)
        workers = sorted(self._client.scheduler_info()["workers"])
        futures = [self._client.submit(classify_task, self._shared[1], lo[part], hi[part],  # each chunk names a
                                       excluded_radius=excluded_radius, workers=[workers[i % len(workers)]],
                                       allow_other_workers=True, pure=False)  # worker in turn, loosely
                   for i, part in enumerate(parts)]
        return tuple(np.concatenate(column) for column in zip(*self._client.gather(futures)))


@contextlib.contextmanager
def cell_pool() -> Iterator[CellPool | None]:
    """Within a task on a Dask worker: a :class:`CellPool` of that worker's cluster; elsewhere None
    (the cells are then classified in this process)."""
    try:
        from distributed import get_worker, worker_client
        get_worker()
    except (ImportError, ValueError):
        yield None
        return
    with worker_client() as client:
        yield CellPool(client)
