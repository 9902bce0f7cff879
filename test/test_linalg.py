"""kf_estimator.linalg against numpy / scipy oracles."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from kf_estimator.linalg import (
    inverse_spd,
    psd_sqrt,
    readonly,
    readonly_view,
    reduced_factor,
    robust_sqrt,
    sym,
    sym_inplace,
)


def _spd(k: int, seed: int, rank: int | None = None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    F = rng.standard_normal((k, k if rank is None else rank))
    return F @ F.T + (1e-3 * np.eye(k) if rank is None else 0.0)


def test_sym_is_the_symmetric_part_and_the_in_place_form_gives_the_same_numbers() -> None:
    M = np.random.default_rng(0).standard_normal((5, 5))
    S = sym(M)
    np.testing.assert_array_equal(S, S.T)
    np.testing.assert_allclose(S, (M + M.T) / 2.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(S - M, -(M - M.T) / 2.0, atol=1e-15)   # M = sym part + antisymmetric part
    W = M.copy()
    assert sym_inplace(W) is W
    np.testing.assert_array_equal(W, S)


@pytest.mark.parametrize("rank", [None, 2])
def test_psd_sqrt_factors_a_psd_matrix(rank: int | None) -> None:
    M = _spd(5, 1, rank)
    L = psd_sqrt(M)
    np.testing.assert_allclose(L @ L.T, M, atol=1e-12)


def test_psd_sqrt_clips_negative_eigenvalues() -> None:
    V = scipy.linalg.qr(np.random.default_rng(2).standard_normal((4, 4)))[0]
    lam = np.array([3.0, 1.0, 0.0, -0.5])
    L = psd_sqrt(V @ np.diag(lam) @ V.T)
    np.testing.assert_allclose(L @ L.T, V @ np.diag(np.clip(lam, 0, None)) @ V.T, atol=1e-12)


def test_reduced_factor_keeps_the_rank_of_the_matrix() -> None:
    M = _spd(6, 3, rank=2)
    F = reduced_factor(M)
    assert F.shape == (6, np.linalg.matrix_rank(M)) == (6, 2)
    np.testing.assert_allclose(F @ F.T, M, atol=1e-12)
    assert F.flags.c_contiguous
    assert reduced_factor(np.zeros((3, 3))).shape == (3, 0)
    # a residue below tol x the given scale is dropped
    assert reduced_factor(1e-20 * np.eye(3), scale=1.0).shape == (3, 0)


def test_robust_sqrt_is_cholesky_when_positive_definite() -> None:
    P = _spd(5, 4)
    np.testing.assert_allclose(robust_sqrt(P), scipy.linalg.cholesky(P, lower=True), rtol=1e-12, atol=1e-14)


def test_robust_sqrt_factors_a_singular_matrix_and_flags_a_non_finite_one() -> None:
    P = _spd(5, 5, rank=3)
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(P - 1e-9 * np.eye(5))   # not positive definite: Cholesky alone would fail
    L = robust_sqrt(P)
    np.testing.assert_allclose(L @ L.T, P, atol=1e-10)
    bad = P.copy()
    bad[0, 0] = np.nan
    assert not np.isfinite(robust_sqrt(bad)).all()   # for the caller's non-finite guard


@pytest.mark.parametrize("k", [1, 2, 4])
def test_inverse_spd_matches_scipy_and_is_exactly_symmetric(k: int) -> None:
    S = _spd(k, 6)
    Si = inverse_spd(S)
    np.testing.assert_allclose(Si, scipy.linalg.inv(S), rtol=1e-10)
    np.testing.assert_array_equal(Si, Si.T)


def test_inverse_spd_falls_back_for_matrices_that_are_not_positive_definite() -> None:
    np.testing.assert_array_equal(inverse_spd(np.array([[-2.0]])), [[0.0]])   # no information
    indefinite = np.array([[1.0, 2.0], [2.0, 1.0]])
    np.testing.assert_allclose(inverse_spd(indefinite), np.linalg.inv(indefinite), rtol=1e-12)
    singular = np.array([[1.0, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(inverse_spd(singular), np.linalg.pinv(singular), rtol=1e-12)


def test_readonly_copies_and_readonly_view_shares() -> None:
    a = np.arange(4.0)
    r = readonly(a)
    assert not r.flags.writeable and not np.shares_memory(r, a)
    v = readonly_view(a)
    assert not v.flags.writeable and np.shares_memory(v, a) and a.flags.writeable
    with pytest.raises(ValueError):
        v[0] = 1.0
    a[0] = 7.0
    assert v[0] == 7.0 and r[0] == 0.0
