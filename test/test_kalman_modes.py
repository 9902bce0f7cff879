"""The KalmanFilter's update modes (kalman_modes) and the particle filter's named records, against
formulas written out here and python-control's DARE."""
from __future__ import annotations

import copy
import pickle

import control
import numpy as np
import pytest
from estimator_cases import correlated_model, seed_model, simulate_model

from kf_estimator.estimators.kalman import KalmanFilter
from kf_estimator.estimators.kalman_modes import FixedGains, ModelGain, PendingUpdate, SteadyState, TimeVarying
from kf_estimator.estimators.particle import ParticleFilter
from kf_estimator.estimators.particle_cloud import CloudState, OptimalGain


@pytest.mark.parametrize("opts, mode", [({}, TimeVarying), ({"steady_state": True}, SteadyState),
                                        ({"use_model_gain": True}, ModelGain),
                                        ({"use_model_gain": True, "steady_state": True}, SteadyState)])
def test_each_option_set_selects_its_mode(opts: dict, mode: type) -> None:
    kf = KalmanFilter(seed_model("seed000_linsys2"), **opts)
    assert type(kf._mode) is mode


def test_time_varying_correction_leaves_G_w_hat_and_the_joseph_terms_to_the_prediction() -> None:
    m = correlated_model()
    kf = KalmanFilter(m)
    u, y = np.array([0.3]), np.array([0.2, -0.1])
    x0, P0 = kf.x.copy(), kf.P.copy()
    r = kf.correct(y, u)
    pend = kf._pending
    assert isinstance(pend, PendingUpdate) and pend.full and pend.gains is None
    # independent formulas: S = C P C' + R, w(k|k) = N S^-1 e, x(k+1|k) = A x(k|k) + B u + G w(k|k)
    S = m.C @ P0 @ m.C.T + m.R
    e = y - (m.C @ x0 + m.D @ u)
    w_hat = m.N @ np.linalg.solve(S, e)
    np.testing.assert_allclose(pend.x_shift, m.G @ w_hat, rtol=1e-12)
    kf.predict(u)
    np.testing.assert_allclose(kf.x, m.A @ r.x + m.B @ u + m.G @ w_hat, rtol=1e-12)


def test_steady_state_gains_are_the_dare_ones_cached_per_mask() -> None:
    m = correlated_model()
    kf = KalmanFilter(m, steady_state=True)
    mode = kf._mode
    all_rows = np.ones(2, dtype=bool)
    c = mode.fixed_gains(kf, all_rows, None)
    assert isinstance(c, FixedGains) and c is kf._frozen and c is mode.fixed_gains(kf, all_rows, None)
    P, _, _ = control.dare(m.A.T, m.C.T, m.G @ m.Q @ m.G.T, m.R, S=m.G @ m.N)
    S = m.C @ P @ m.C.T + m.R
    Kp = np.linalg.solve(S, (m.A @ P @ m.C.T + m.G @ m.N).T).T
    M = np.linalg.solve(S, m.C @ P).T
    np.testing.assert_allclose(c.Kp, Kp, rtol=1e-8)
    np.testing.assert_allclose(c.M, M, rtol=1e-8)
    np.testing.assert_allclose(c.Kw, Kp - m.A @ M, rtol=1e-8, atol=1e-12)
    first = np.array([True, False])
    assert mode.fixed_gains(kf, first, first.tobytes()) is mode.fixed_gains(kf, first, first.tobytes())
    u, y, _ = simulate_model(m, 50, seed=4)
    for k in range(50):
        kf.step(u[k], y[k] if k % 3 else np.array([y[k, 0], np.nan]))
        assert kf._P is mode.P_fixed


def test_model_gain_covariance_follows_the_fixed_gain_predictor() -> None:
    m = seed_model("seed000_linsys2")
    kf = KalmanFilter(m, use_model_gain=True, P0=np.eye(m.n))
    nz = m.noise()
    K = m.K
    F = m.A - K @ m.C
    GNK = nz.G @ nz.N @ K.T
    u, y, _ = simulate_model(m, 5, seed=1)
    for k in range(5):
        x, P = kf.x.copy(), kf.P.copy()
        r = kf.correct(y[k], u[k])
        np.testing.assert_array_equal(r.x, x)                     # no filter correction
        np.testing.assert_allclose(kf._pending.x_shift, K @ r.innovation, rtol=1e-12)
        kf.predict(u[k])
        P_next = F @ P @ F.T + nz.G @ nz.Q @ nz.G.T - GNK - GNK.T + K @ nz.R @ K.T
        np.testing.assert_allclose(kf.P, P_next, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(kf.x, m.A @ x + m.B @ u[k] + K @ r.innovation, rtol=1e-12)


def test_pf_optimal_gain_record_is_the_kalman_correction_of_its_transition_noise() -> None:
    m = correlated_model()
    pf = ParticleFilter(m, particles=50)
    mask = np.ones(2, dtype=bool)
    key = (mask.tobytes(), 1)
    g = pf._gain(key, mask)
    assert isinstance(g, OptimalGain)
    Sig = pf._sigma(key).Sigma
    # Sigma = G (Q - N R^-1 N') G' after a full correction
    np.testing.assert_allclose(Sig, m.G @ (m.Q - m.N @ np.linalg.solve(m.R, m.N.T)) @ m.G.T, atol=1e-15)
    S = m.C @ Sig @ m.C.T + m.R
    L = Sig @ m.C.T @ np.linalg.inv(S)
    IL = np.eye(3) - L @ m.C
    np.testing.assert_allclose(g.L, L, rtol=1e-10)
    np.testing.assert_allclose(g.S_output, S, rtol=1e-12)
    np.testing.assert_allclose(g.post, IL @ Sig @ IL.T + L @ m.R @ L.T, atol=1e-14)
    np.testing.assert_allclose(g.F @ g.F.T, g.post, atol=1e-12)
    np.testing.assert_array_equal(g.LF, np.hstack([g.L, g.F]))
    np.testing.assert_allclose(g.fused, np.hstack([m.A, np.zeros((3, 1)), m.A @ g.LF]), rtol=1e-15)


def test_pf_cloud_state_survives_copies_mid_step() -> None:
    m = correlated_model()
    u, y, _ = simulate_model(m, 30, seed=2)
    pf = ParticleFilter(m, particles=100, seed=3)
    for k in range(10):
        pf.step(u[k], y[k])
    pf.correct(y[10], u[10])                  # a correction pending its prediction
    assert isinstance(pf._cloud, CloudState) and pf._cloud.pending_mask is not None
    twins = [copy.deepcopy(pf), pickle.loads(pickle.dumps(pf))]
    for est in [pf, *twins]:
        est.predict(u[10])
    for k in range(11, 30):
        ref = pf.step(u[k], y[k])
        for twin in twins:
            np.testing.assert_array_equal(twin.step(u[k], y[k]).x, ref.x)
