"""Shared pytest configuration for the CoILS test suite.

Under CI (the environment variable ``CI`` set, as ``.ci/run`` runs), hypothesis runs
derandomized: the same examples on every run, so a failure reproduces and a pass is no luck.
"""
import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: takes more than a few seconds; deselected by default, run with -m slow")
