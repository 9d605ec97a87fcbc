"""A worker lost while it runs a check makes that check inconclusive, never a pass.

A real local Dask cluster runs the grid check; its worker processes are killed (SIGKILL) as soon
as the check reports its first stage, with the scheduler allowed no retry, so the task ends in
the cluster's own ``KilledWorker``.
"""
from __future__ import annotations

import os
import signal

import dask
import pytest

from tests.verify.conftest import tiny_model
from verify import _certify, _cluster, certify


@pytest.mark.slow
def test_a_worker_killed_during_a_check_makes_it_inconclusive(monkeypatch):
    killed = []

    def follow_and_kill(client, topic, show):
        pids = list(client.run(os.getpid).values())

        def on_event(event):
            if event[1]["check"] == "grid" and not killed:
                for pid in pids:
                    os.kill(pid, signal.SIGKILL)
                killed.extend(pids)
            show(event[1]["check"], event[1]["stage"])

        client.subscribe_topic(topic, on_event)

    monkeypatch.setattr(_cluster, "follow_stages", follow_and_kill)
    monkeypatch.setattr(_certify, "default_workers", lambda: 2)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        certificate = certify(tiny_model(), "vanderpol", checks=["model", "grid"], required=["grid"], workers=2)
    assert killed, "no worker was killed: the check never reported a stage from the cluster"
    grid = certificate.checks["grid"]
    assert grid.status == "inconclusive" and "was lost" in grid.summary and "KilledWorker" in grid.summary
    assert not grid.terms and certificate.verdict == "inconclusive"
    assert certificate.exit_code() == 3
