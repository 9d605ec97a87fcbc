"""Tests of the rigorous positive-definiteness proof (Rump 2006)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from verify.arithmetic._psd import certify_positive_definite

import mpmath  # noqa: E402  (a declared test dependency: these tests must never skip)


def _random_spd(rng, n, smallest):
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    eig = np.concatenate([[smallest], rng.uniform(1, 10, n - 1)])
    a = (q * eig) @ q.T
    return np.triu(a) + np.triu(a, 1).T


def test_identity_and_well_conditioned_matrices_are_certified():
    rng = np.random.default_rng(0)
    assert certify_positive_definite(np.eye(5)).is_definite
    for n in (1, 2, 10, 60):
        res = certify_positive_definite(_random_spd(rng, n, 0.5))
        assert res.is_definite and 0 < res.shift < 1e-10


def test_indefinite_and_semidefinite_matrices_are_rejected():
    assert not certify_positive_definite(np.array([[1.0, 2.0], [2.0, 1.0]])).is_definite
    assert not certify_positive_definite(np.array([[1.0, 1.0], [1.0, 1.0]])).is_definite
    assert not certify_positive_definite(np.diag([1.0, 0.0])).is_definite
    assert not certify_positive_definite(-np.eye(3)).is_definite


def test_definite_matrices_below_the_shift_are_rejected():
    assert not certify_positive_definite(np.diag([1.0, 1e-17])).is_definite
    rng = np.random.default_rng(1)
    a = _random_spd(rng, 20, 1e-15)
    res = certify_positive_definite(a)
    assert not res.is_definite
    assert certify_positive_definite(a + 1e-10 * np.eye(20)).is_definite


def test_error_bound_is_accounted_for():
    a = np.eye(4)
    assert certify_positive_definite(a, np.full((4, 4), 0.2)).is_definite
    assert not certify_positive_definite(a, np.full((4, 4), 0.3)).is_definite  # 4 * 0.3 > 1
    res = certify_positive_definite(a, np.full((4, 4), 0.1))
    assert res.shift >= 0.4


def test_malformed_input_raises():
    with pytest.raises(ValueError):
        certify_positive_definite(np.array([[1.0, 0.5], [0.4, 1.0]]))
    with pytest.raises(ValueError):
        certify_positive_definite(np.ones((2, 3)))
    with pytest.raises(ValueError):
        certify_positive_definite(np.eye(2), -np.ones((2, 2)))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 7), st.floats(-1e-12, 1e-12))
def test_a_certificate_implies_positive_eigenvalues_in_high_precision(seed, n, t):
    """Matrices at the edge of definiteness: whenever certified, the exact matrix is PD."""
    rng = np.random.default_rng(seed)
    b = rng.normal(size=(n, n - 1))
    a = b @ b.T  # singular
    a = np.triu(a) + np.triu(a, 1).T
    a[np.diag_indices(n)] += t * np.trace(a)
    if certify_positive_definite(a).is_definite:
        mpmath.mp.prec = 300
        eig = mpmath.eigsy(mpmath.matrix(a.tolist()), eigvals_only=True)
        assert min(eig) > 0
