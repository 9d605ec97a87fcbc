"""Fixtures of the refinement tests: the verification tests' single-thread setting applies here too."""
from tests.verify.conftest import _single_thread  # noqa: F401  (an autouse fixture)
