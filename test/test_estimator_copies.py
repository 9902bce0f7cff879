"""A copied estimator (copy.deepcopy, pickle) continues exactly as the original.

The fused steps write into preallocated buffers through views, which a copy would otherwise
turn into arrays of their own (a copied fresh KF then ran with P = 0 in its joint product).
Oracle: the original estimator on the same data.
"""
from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
from conftest import LINSYS2, simulate_linsys2

from kf_estimator.estimators.factory import build_estimator
from kf_estimator.model.model_file import load_model

CASES = [("kalman", {}), ("kalman", {"freeze_tol": 0.0}), ("kalman", {"steady_state": True}), ("ekf", {}),
         ("ukf", {"alpha": 0.5}), ("pf", {"particles": 200, "seed": 1})]


@pytest.mark.parametrize("kind, opts", CASES)
@pytest.mark.parametrize("steps_before", [0, 10])
def test_a_deep_copy_continues_exactly_as_the_original(kind, opts, steps_before):
    u, y, model = simulate_linsys2(60, seed=99)
    est = build_estimator(kind, model, **opts)
    for k in range(steps_before):
        est.step(u[k], y[k])
    twin = copy.deepcopy(est)
    for k in range(steps_before, 60):
        y_k = y[k] if k % 7 else np.full_like(y[k], np.nan)   # skipped corrections too
        a, b = est.step(u[k], y_k), twin.step(u[k], y_k)
        np.testing.assert_array_equal(a.y_pred, b.y_pred)
        np.testing.assert_array_equal(a.S, b.S)
    np.testing.assert_array_equal(est.x, twin.x)
    np.testing.assert_array_equal(est.P, twin.P)


_LINSYS2 = load_model(LINSYS2)


def _f_linsys2(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A user f (module level, so it pickles): the LINSYS2 model's A x + B u."""
    return _LINSYS2.A @ x + _LINSYS2.B @ u


def _h_linsys2(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return _LINSYS2.C @ x + _LINSYS2.D @ u


def _user_functions(kind: str) -> object:
    """The EKF (numerical Jacobians) or UKF with the model given as user f, h."""
    from kf_estimator.estimators.ekf import ExtendedKalmanFilter
    from kf_estimator.estimators.ukf import UnscentedKalmanFilter

    cls = ExtendedKalmanFilter if kind == "ekf" else UnscentedKalmanFilter
    return cls(_LINSYS2, f=_f_linsys2, h=_h_linsys2)


PICKLE_CASES = CASES + [("ekf", "user functions"), ("ukf", "user functions")]


@pytest.mark.parametrize("kind, opts", PICKLE_CASES)
def test_an_unpickled_estimator_continues_exactly_as_the_original(kind, opts):
    """Every estimator pickles (its default functions are bound methods, not closures; user
    functions when they pickle themselves) and the copy continues exactly."""
    u, y, model = simulate_linsys2(40, seed=3)
    est = _user_functions(kind) if opts == "user functions" else build_estimator(kind, _LINSYS2, **opts)
    est.step(u[0], y[0])
    twin = pickle.loads(pickle.dumps(est))
    for k in range(1, 40):
        a, b = est.step(u[k], y[k]), twin.step(u[k], y[k])
        np.testing.assert_array_equal(a.y_pred, b.y_pred)
        np.testing.assert_array_equal(a.S, b.S)
    np.testing.assert_array_equal(est.x, twin.x)
