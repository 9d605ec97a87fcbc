"""Shared pytest configuration for the CoILS test suite.

Under CI (the environment variable ``CI`` set, as ``.ci/run`` runs), hypothesis runs
derandomized: the same examples on every run, so a failure reproduces and a pass is no luck.
"""
import os

import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: takes more than a few seconds; deselected by default, run with -m slow")


@pytest.fixture(autouse=True)
def _checks_in_one_process(monkeypatch):
    """Verification in a test runs its checks in the test's process unless the test asks for a
    cluster (``workers=2``, as tests/verify/test_cli.py does): starting a Dask cluster per
    verification doubled the default run. The slow tests run ``coils-verify`` as a command, on
    the default cluster."""
    from verify import _certify

    monkeypatch.setattr(_certify, "default_workers", lambda: 1)
