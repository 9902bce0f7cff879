"""Linear Kalman filter against independent oracles: MATLAB (pykalman's robot.mat), filterpy,
python-control's DARE, and the seed documents."""
from __future__ import annotations

import numpy as np
import pytest
from estimator_cases import correlated_model, seed_model, simulate_model
from filterpy.kalman import KalmanFilter as FilterPyKF
from pykalman.datasets import load_robot

from kf_estimator.estimators import KalmanFilter, run
from kf_estimator.estimators.design import dare_design
from kf_estimator.model.discretise import discretise
from kf_estimator.model.statespace import StateSpaceModel


def robot_model() -> tuple[StateSpaceModel, object]:
    """pykalman's robot data as a model: offsets b_t and d enter as inputs u = [b_t; 1]."""
    d = load_robot()
    B = np.hstack([np.eye(5), np.zeros((5, 1))])
    D = np.hstack([np.zeros((2, 5)), d.observation_offset.reshape(2, 1)])
    model = StateSpaceModel(A=d.transition_matrix, B=B, C=d.observation_matrix, D=D, Ts=1.0,
                            Q=d.transition_covariance, R=d.observation_covariance,
                            x0=d.initial_state_mean, P0=d.initial_state_covariance, name="robot")
    return model, d


@pytest.mark.parametrize("options", [{}, {"freeze_tol": 0.0}])
def test_matches_matlab_filtered_means_and_covariances(options: dict) -> None:
    """robot.mat holds MATLAB's filtered means/covariances; observation 0 is masked (no correction)."""
    model, d = robot_model()
    kf = KalmanFilter(model, **options)
    Z = d.observations
    mask = np.ma.getmaskarray(Z)
    X, P = [], []
    for t in range(Z.shape[0]):
        b = d.transition_offsets[min(t, d.transition_offsets.shape[0] - 1)]
        r = kf.step(np.concatenate([b, [1.0]]), None if mask[t].all() else np.asarray(Z[t]))
        X.append(r.x)
        P.append(r.P)
    X, P = np.array(X), np.array(P)
    np.testing.assert_allclose(X, d.filtered_state_means, rtol=1e-6, atol=1e-6 * np.abs(d.filtered_state_means).max())
    np.testing.assert_allclose(P, d.filtered_state_covariances, rtol=1e-6,
                               atol=1e-6 * np.abs(d.filtered_state_covariances).max())


def test_step_by_step_against_filterpy() -> None:
    """UAV model (2 outputs, seed 001's V and W = B Q B'): x, P, S, innovation equal filterpy's."""
    m = seed_model("seed001_uav_lateral")
    u, y, _ = simulate_model(m, 300, seed=3, u_std=0.5)
    P0 = np.diag([1e-2, 1e-2, 1e-2, 1e-2])
    kf = KalmanFilter(m, P0=P0, freeze_tol=0.0)
    fp = FilterPyKF(dim_x=4, dim_z=2, dim_u=1)
    fp.F, fp.H, fp.B, fp.Q, fp.R = m.A.copy(), m.C.copy(), m.B.copy(), m.Q.copy(), m.R.copy()
    fp.x, fp.P = np.zeros(4), P0.copy()
    for k in range(300):
        r = kf.step(u[k], y[k])
        fp.update(y[k])
        scale = max(1.0, np.abs(fp.x).max())
        np.testing.assert_allclose(r.x, fp.x, rtol=1e-9, atol=1e-11 * scale)
        np.testing.assert_allclose(r.P, fp.P, rtol=1e-8, atol=1e-12 * np.abs(fp.P).max())
        np.testing.assert_allclose(r.S, fp.S, rtol=1e-7, atol=1e-10 * np.abs(fp.S).max())
        np.testing.assert_allclose(r.innovation, fp.y, rtol=1e-6, atol=1e-10 * np.abs(y[k]).max())
        fp.predict(u=u[k])
        np.testing.assert_allclose(kf.P, fp.P, rtol=1e-8, atol=1e-12 * np.abs(fp.P).max())


def test_correlated_noise_against_filterpy_on_the_decorrelated_model() -> None:
    """N != 0: the KF equals filterpy on the equivalent uncorrelated model
    x+ = (A - G N R^-1 C) x + (B - G N R^-1 D) u + G N R^-1 y + G w~,  Q~ = Q - N R^-1 N'."""
    m = correlated_model()
    u, y, _ = simulate_model(m, 200, seed=5)
    J = m.G @ m.N @ np.linalg.inv(m.R)
    fp = FilterPyKF(dim_x=3, dim_z=2, dim_u=3)
    fp.F, fp.H, fp.R = m.A - J @ m.C, m.C.copy(), m.R.copy()
    fp.B = np.hstack([m.B - J @ m.D, J])
    fp.Q = m.G @ (m.Q - m.N @ np.linalg.inv(m.R) @ m.N.T) @ m.G.T
    fp.x, fp.P = np.zeros(3), np.eye(3)
    kf = KalmanFilter(m, freeze_tol=0.0)
    for k in range(200):
        # filterpy's observation model has no D u: feed y - D u
        yk = y[k] - m.D @ u[k]
        r = kf.step(u[k], y[k])
        fp.update(yk)
        np.testing.assert_allclose(r.x, fp.x, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(r.P, fp.P, rtol=1e-9, atol=1e-12)
        fp.predict(u=np.concatenate([u[k], y[k]]))
        np.testing.assert_allclose(kf.x, fp.x, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(kf.P, fp.P, rtol=1e-9, atol=1e-12)


def _fused_cases() -> list:
    """(model, options, input std, tolerance): p = 1 with and without correlated noise, p = 2 with and without."""
    lin = seed_model("seed000_linsys2")
    s2 = float(lin.noise_variance[0, 0])
    uav = seed_model("seed001_uav_lateral")
    return [
        pytest.param(lin, {"P0": 1e-4 * np.eye(7)}, 20.0, 1e-12, id="linsys2-correlated"),
        pytest.param(lin, {"Q": s2 * lin.K @ lin.K.T, "R": [[s2]], "P0": np.eye(7)}, 20.0, 1e-12, id="linsys2-N0"),
        pytest.param(correlated_model(), {}, 1.0, 1e-12, id="correlated"),
        pytest.param(uav, {"P0": uav.Q + 1e-6 * np.eye(4)}, 0.5, 2e-9, id="uav"),
    ]


@pytest.mark.parametrize("model,options,std,rel", _fused_cases())
def test_fused_riccati_step_equals_correct_then_predict(model: StateSpaceModel, options: dict, std: float,
                                                        rel: float) -> None:
    """freeze_tol=0: the fused step (JosephStep, which carries C P(k+1|k), S(k+1) and C x(k+1|k) from
    one step to the next) gives the numbers of separate correct() + predict() calls (joseph_correct,
    predict_covariance), also on the steps right after partial and skipped corrections and after a
    reset, where nothing carried may be reused; its P(k|k) and P(k+1|k) are exactly symmetric.
    Tolerance: the problem's rounding sensitivity (~4e-10 on the ill-conditioned UAV model)."""
    u, y, _ = simulate_model(model, 300, seed=21, u_std=std)
    y = y.copy()
    y[40::37, 0] = np.nan          # partial (p = 2) or skipped (p = 1) corrections
    y[55::61, :] = np.nan          # skipped corrections
    fused, split = KalmanFilter(model, freeze_tol=0.0, **options), KalmanFilter(model, freeze_tol=0.0, **options)
    keys = ("x", "y_pred", "y_corr", "innovation", "S", "nis", "P")
    got: dict = {(i, key): [] for i in range(2) for key in keys + ("x+", "P+")}
    for k in range(300):
        if k == 150:
            fused.reset()
            split.reset()
        r = fused.step(u[k], y[k])
        s = split.correct(y[k], u[k])
        split.predict(u[k])
        for i, (est, res) in enumerate(((fused, r), (split, s))):
            for key in keys:
                got[i, key].append(np.copy(getattr(res, key)))
            got[i, "x+"].append(est.x.copy())
            got[i, "P+"].append(est.P.copy())
        np.testing.assert_array_equal(r.P, r.P.T)
        np.testing.assert_array_equal(fused.P, fused.P.T)
    assert 0 < fused.health.nonfinite_measurements == split.health.nonfinite_measurements
    for key in keys + ("x+", "P+"):
        a, b = np.array(got[0, key], dtype=float), np.array(got[1, key], dtype=float)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        ok = np.isfinite(b)
        np.testing.assert_allclose(a[ok], b[ok], rtol=0, atol=rel * np.abs(b[ok]).max(), err_msg=key)


@pytest.mark.parametrize("bad", ["P off-diagonal NaN", "x Inf"])
def test_fused_riccati_step_resets_on_a_non_finite_prior(bad: str) -> None:
    """The fused step's finiteness check (sums of its states and of every entry of J Pa J') catches a
    non-finite prior that its own outputs carry, here an off-diagonal NaN of P or an Inf state entry."""
    m = seed_model("seed000_linsys2")
    u, y, _ = simulate_model(m, 60, seed=5, u_std=20.0)
    kf = KalmanFilter(m, freeze_tol=0.0)
    for k in range(50):
        kf.step(u[k], y[k])
    x, P = kf.x.copy(), kf.P.copy()
    if bad.startswith("P"):
        P[2, 3] = P[3, 2] = np.nan
    else:
        x[1] = np.inf
    kf.reset(x, P)
    with np.errstate(all="ignore"):
        kf.step(u[50], y[50])
    assert kf.health.resets == 1
    np.testing.assert_array_equal(kf.x, kf.system.x0)     # back to the model's start


def test_fused_riccati_step_keeps_a_tiny_process_noise() -> None:
    """Q = 1e-20 x the model's (R ~ 0.05): the steady P(k+1|k) it alone sustains is the split filter's
    (JosephStep writes the noise as its rank's unit components from the scale-free correlation matrix,
    so a tiny but real noise is not taken for rounding)."""
    m = correlated_model()
    options = {"Q": 1e-20 * m.Q, "N": np.zeros((2, 2))}
    u, y, _ = simulate_model(m, 3000, seed=2)
    fused, split = KalmanFilter(m, freeze_tol=0.0, **options), KalmanFilter(m, freeze_tol=0.0, **options)
    for k in range(3000):
        fused.step(u[k], y[k])
        split.correct(y[k], u[k])
        split.predict(u[k])
    assert 0.0 < np.abs(split.P).max() < 1e-9
    np.testing.assert_allclose(fused.P, split.P, rtol=0, atol=1e-9 * np.abs(split.P).max())


def test_seed001_time_varying_covariance_converges_to_the_dare() -> None:
    """Seed 001: P(N) of the time-varying filter (started at P(1) = W) converges to the DARE solution."""
    m = seed_model("seed001_uav_lateral")
    W = m.B @ np.array([[0.03]]) @ m.B.T
    np.testing.assert_allclose(W, m.Q, rtol=1e-12)     # the model file's Q is W = B Q B' with Q = 0.03
    kf = KalmanFilter(m, P0=W, freeze_tol=0.0)
    u, y, _ = simulate_model(m, 1500, seed=1, u_std=0.5)
    for k in range(1500):
        kf.step(u[k], y[k])
    nz = m.noise()
    d = dare_design(m.A, m.C, nz.G, nz.Q, nz.R)
    np.testing.assert_allclose(kf.P, d.P, rtol=1e-8, atol=1e-10 * np.abs(d.P).max())


def test_frozen_gains_give_the_same_numbers() -> None:
    """Gain freezing after Riccati convergence changes nothing beyond the recursion's own rounding
    noise (on this ill-conditioned UAV model, P itself fluctuates ~1e-11 relative step to step)."""
    m = seed_model("seed001_uav_lateral")
    u, y, _ = simulate_model(m, 1500, seed=2, u_std=0.5)
    kf = KalmanFilter(m, P0=m.Q)
    b = run(kf, u, y)
    assert kf._frozen is not None      # the fast path was actually exercised
    ref = run(KalmanFilter(m, P0=m.Q, freeze_tol=0.0), u, y)
    np.testing.assert_allclose(b.x, ref.x, rtol=0, atol=1e-9 * np.abs(ref.x).max())
    np.testing.assert_allclose(b.y_pred, ref.y_pred, rtol=0, atol=1e-9 * np.abs(y).max())
    np.testing.assert_allclose(b.y_corr, ref.y_corr, rtol=0, atol=1e-9 * np.abs(y).max())
    np.testing.assert_allclose(b.S, ref.S, rtol=1e-8)
    np.testing.assert_allclose(b.nis, ref.nis, rtol=1e-6)


def test_steady_state_filter_is_the_dare_filter() -> None:
    """steady_state=True: x(k|k) = x + M e, x(k+1|k) = A x + B u + Kp e with the python-control gains."""
    m = correlated_model()
    u, y, _ = simulate_model(m, 300, seed=7)
    kf = KalmanFilter(m, steady_state=True)
    d = dare_design(m.A, m.C, m.G, m.Q, m.R, m.N)
    x = np.zeros(3)
    for k in range(300):
        r = kf.step(u[k], y[k])
        e = y[k] - m.C @ x - m.D @ u[k]
        np.testing.assert_allclose(r.innovation, e, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(r.x, x + d.filter_gain @ e, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(r.P, d.P_filtered, rtol=1e-12)
        np.testing.assert_allclose(r.S, d.S, rtol=1e-12)
        x = m.A @ x + m.B @ u[k] + d.predictor_gain @ e
        np.testing.assert_allclose(kf.x, x, rtol=1e-10, atol=1e-12)
    # and the time-varying filter ends on the same numbers
    tv = KalmanFilter(m, freeze_tol=0.0)
    tr = run(tv, u, y)
    np.testing.assert_allclose(tv.P, d.P, rtol=1e-9)
    np.testing.assert_allclose(tr.x[-1], r.x, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("steady", [False, True])
def test_use_model_gain_runs_the_innovations_predictor(steady: bool) -> None:
    """Seed 000 linsys2 with "use the Kalman gain K from the model": x+ = A x + B u + K e, P -> 0."""
    m = seed_model("seed000_linsys2")
    u, y, _ = simulate_model(m, 400, seed=4, u_std=20.0)
    kf = KalmanFilter(m, use_model_gain=True, steady_state=steady, P0=1e-4 * np.eye(7))
    x = np.zeros(7)
    for k in range(400):
        r = kf.step(u[k], y[k])
        e = y[k] - m.C @ x
        np.testing.assert_allclose(r.y_pred, m.C @ x, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(r.x, x, rtol=1e-12, atol=1e-14)     # no filter correction
        x = m.A @ x + m.B @ u[k] + m.K @ e
        np.testing.assert_allclose(kf.x, x, rtol=1e-10, atol=1e-13)
    assert np.abs(kf.P).max() < 1e-10
    np.testing.assert_allclose(r.S, m.noise_variance, rtol=1e-6)


def test_time_varying_filter_on_an_innovations_model_reaches_K() -> None:
    """Default (Riccati) filter on linsys2: the effective predictor gain A M + G Mw converges to K."""
    m = seed_model("seed000_linsys2")
    u, y, _ = simulate_model(m, 1500, seed=4, u_std=20.0)
    a = run(KalmanFilter(m), u, y)
    b = run(KalmanFilter(m, use_model_gain=True), u, y)
    np.testing.assert_allclose(a.y_pred[-200:], b.y_pred[-200:], rtol=0, atol=1e-6 * np.abs(y).max())


def test_continuous_model_is_sampled_at_the_prediction_period() -> None:
    """linsys1 (continuous) runs at 5 ms on its ZOH + Van Loan sampled model; without a period it is refused."""
    m = seed_model("seed000_linsys1_continuous")
    with pytest.raises(ValueError, match="prediction_period"):
        KalmanFilter(m)
    kf = KalmanFilter(m, prediction_period=0.005, steady_state=True)
    md = discretise(m, 0.005)
    np.testing.assert_allclose(kf.system.A, md.A)
    np.testing.assert_allclose(kf.system.R, m.noise_variance / 0.005)
    # its steady-state gain is the DARE gain of the sampled noise (stable predictor)
    assert np.max(np.abs(kf.design.closed_loop_poles)) < 1.0
    with pytest.raises(ValueError, match="use_model_gain"):
        KalmanFilter(m, prediction_period=0.005, use_model_gain=True)


def test_output_and_forecast() -> None:
    """output() = (C x + D u, C P C' + R); forecast() propagates the held state open loop."""
    m = correlated_model()
    kf = KalmanFilter(m, x0=[1.0, -1.0, 0.5], P0=np.diag([1.0, 2.0, 3.0]))
    u = np.array([0.2])
    y, S = kf.output(u)
    np.testing.assert_allclose(y, m.C @ kf.x + m.D @ u)
    np.testing.assert_allclose(S, m.C @ kf.P @ m.C.T + m.R)
    F = kf.forecast(u, 3)
    x = kf.x.copy()
    for i in range(3):
        np.testing.assert_allclose(F[i], m.C @ x + m.D @ u, rtol=1e-12)
        x = m.A @ x + m.B @ u
    np.testing.assert_array_equal(kf.x, [1.0, -1.0, 0.5])   # unchanged
    # mid-step (after correct): rows start after the current step, including G w(k|k)
    r = kf.correct(np.array([0.3, -0.2]), u)
    w_hat = kf._pending.correction.w_hat
    F2 = kf.forecast(u, 2)
    x1 = m.A @ r.x + m.B @ u + m.G @ w_hat
    np.testing.assert_allclose(F2[0], m.C @ x1 + m.D @ u, rtol=1e-12)
    kf.predict(u)
    np.testing.assert_allclose(kf.x, x1, rtol=1e-12)


def test_steady_state_partial_measurements_use_the_subset_gain() -> None:
    """steady_state with NaN entries: the gain of the measured rows from the DARE prior P,
    M_s = P C_s' (C_s P C_s' + R_s)^-1, Kp_s = A M_s + G N_s S_s^-1 (correlated model)."""
    m = correlated_model()
    u, y, _ = simulate_model(m, 120, seed=8)
    y = y.copy()
    y[3::5, 0] = np.nan
    y[4::9, 1] = np.inf
    kf = KalmanFilter(m, steady_state=True)
    d = dare_design(m.A, m.C, m.G, m.Q, m.R, m.N)
    P = d.P
    x = np.zeros(3)
    for k in range(120):
        r = kf.step(u[k], y[k])
        ok = np.isfinite(y[k])
        if not ok.any():      # nothing measured: no correction, open-loop prediction
            assert not r.corrected and np.isnan(r.nis)
            np.testing.assert_allclose(r.x, x, rtol=1e-12)
            x = m.A @ x + m.B @ u[k]
            continue
        Cs, Rs, Ns = m.C[ok], m.R[np.ix_(ok, ok)], m.N[:, ok]
        S = Cs @ P @ Cs.T + Rs
        e = y[k][ok] - Cs @ x - m.D[ok] @ u[k]
        M = P @ Cs.T @ np.linalg.inv(S)
        Kp = m.A @ M + m.G @ Ns @ np.linalg.inv(S)
        np.testing.assert_allclose(r.innovation[ok], e, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(r.x, x + M @ e, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(r.y_corr, m.C @ (x + M @ e) + m.D @ u[k], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(r.nis, e @ np.linalg.solve(S, e), rtol=1e-9)
        x = m.A @ x + m.B @ u[k] + Kp @ e
        np.testing.assert_allclose(kf.x, x, rtol=1e-10, atol=1e-12)
    assert kf.health.nonfinite_measurements == int((~np.isfinite(y)).sum())


def test_state_and_covariance_are_read_only_views():
    """x and P cannot be changed in place (the fused step carries values derived from them to the
    next step); a copy can, and the views follow the filter."""
    model = seed_model("seed000_linsys2")
    kf = KalmanFilter(model, freeze_tol=0.0)
    u, y, _ = simulate_model(model, 20, seed=1)
    for k in range(10):
        kf.step(u[k], y[k])
    with pytest.raises(ValueError, match="read-only"):
        kf.x[0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        kf.P[0, 0] = 1.0
    x = kf.x.copy()
    x[0] += 1.0
    assert kf.x[0] != x[0]
    before = kf.x.copy()
    kf.step(u[10], y[10])
    assert not np.array_equal(kf.x, before)
