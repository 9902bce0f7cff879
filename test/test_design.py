"""Steady-state design against python-control / scipy and the seed-000 "Kest = K" identity."""
from __future__ import annotations

import control
import numpy as np
import pytest
from estimator_cases import correlated_model, seed_model
from scipy.linalg import solve_discrete_are

from kf_estimator.estimators.common import discrete_system
from kf_estimator.estimators.design import care_design, dare_design, model_design, psd_sqrt, system_design


def test_dlqe_returns_the_predictor_gain_not_the_filter_gain() -> None:
    """python-control issue 1173: dlqe's L is A P C'(C P C' + R)^-1; our filter gain M = P C' S^-1."""
    m = seed_model("seed001_uav_lateral")
    nz = m.noise()
    L, P, _ = control.dlqe(m.A, nz.G, m.C, nz.Q, nz.R)
    d = dare_design(m.A, m.C, nz.G, nz.Q, nz.R)
    np.testing.assert_allclose(d.P, P, rtol=1e-9, atol=1e-12 * np.abs(P).max())
    np.testing.assert_allclose(d.predictor_gain, L, rtol=1e-7, atol=1e-9 * np.abs(L).max())
    np.testing.assert_allclose(m.A @ d.filter_gain, L, rtol=1e-7, atol=1e-9 * np.abs(L).max())
    assert np.abs(d.filter_gain - L).max() > 1e-3 * np.abs(L).max()   # they really differ
    S = m.C @ P @ m.C.T + nz.R
    np.testing.assert_allclose(d.filter_gain, P @ m.C.T @ np.linalg.inv(S), rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(d.S, S, rtol=1e-9)
    np.testing.assert_allclose(d.P_filtered, P - d.filter_gain @ S @ d.filter_gain.T, atol=1e-12 * np.abs(P).max())


def test_seed001_rank_checks_are_reported_as_numbers() -> None:
    """Seed 001: 'Both obsv and ctrb matrices show rank 4' for (A, C) and (A, Gv), Gv Gv' = W = B Q B'."""
    m = seed_model("seed001_uav_lateral")
    d = model_design(m)
    assert (d.observability_rank, d.reachability_rank, d.n) == (4, 4, 4)
    assert d.observable and d.reachable
    assert np.max(np.abs(d.closed_loop_poles)) < 1.0
    # decoupled modes: noise on one of three, two of three outputs -> ranks 1 and 2
    A = np.diag([0.5, 0.6, 0.7])
    Q = np.diag([1.0, 0.0, 0.0])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    d3 = dare_design(A, C, np.eye(3), Q, np.eye(2))
    assert (d3.reachability_rank, d3.observability_rank) == (1, 2)


def test_correlated_noise_against_the_decorrelated_scipy_dare() -> None:
    """With N != 0 the DARE equals the uncorrelated DARE of (A - G N R^-1 C, G (Q - N R^-1 N') G')."""
    m = correlated_model()
    Ri = np.linalg.inv(m.R)
    Abar = m.A - m.G @ m.N @ Ri @ m.C
    Qbar = m.G @ (m.Q - m.N @ Ri @ m.N.T) @ m.G.T
    P_ref = solve_discrete_are(Abar.T, m.C.T, Qbar, m.R)
    d = dare_design(m.A, m.C, m.G, m.Q, m.R, m.N)
    np.testing.assert_allclose(d.P, P_ref, rtol=1e-10, atol=1e-13)
    S = m.C @ P_ref @ m.C.T + m.R
    Kp = (m.A @ P_ref @ m.C.T + m.G @ m.N) @ np.linalg.inv(S)
    np.testing.assert_allclose(d.predictor_gain, Kp, rtol=1e-9, atol=1e-13)
    # Kp = A M + G Mw
    np.testing.assert_allclose(m.A @ d.filter_gain + m.G @ d.noise_gain, Kp, rtol=1e-9, atol=1e-13)


def test_seed000_discrete_dare_gain_equals_identified_K() -> None:
    """linsys2: G = K, Q = R = N = noise_variance -> the DARE predictor gain is K, P = 0, S = NV."""
    m = seed_model("seed000_linsys2")
    d = model_design(m)
    np.testing.assert_allclose(d.predictor_gain, m.K, rtol=1e-9, atol=1e-12 * np.abs(m.K).max())
    assert np.abs(d.P).max() < 1e-12
    np.testing.assert_allclose(d.S, m.noise_variance, rtol=1e-9)
    # python-control's dare on the same dual problem agrees
    nv = m.noise_variance
    _, _, Gd = control.dare(m.A.T, m.C.T, m.K @ nv @ m.K.T, nv, S=m.K @ nv)
    np.testing.assert_allclose(Gd.T, m.K, rtol=1e-8, atol=1e-12)


def test_seed000_continuous_kest_equals_identified_K() -> None:
    """linsys1: MATLAB's [~, Kest] = kalman(ss(A, [B G], C, [D H]), Q, R, N) with G = K, Q = R = N = NV
    gives Kest = K; control.lqe (CARE) and our care_design agree."""
    m = seed_model("seed000_linsys1_continuous")
    nv = m.noise_variance
    # control.lqe has no cross covariance: decorrelate, A - G N R^-1 C, Q - N R^-1 N' (= 0 here),
    # then the gain is L_bar + G N R^-1
    G, Ri = m.K, np.linalg.inv(nv)
    L_bar, _, _ = control.lqe(m.A - G @ nv @ Ri @ m.C, G, m.C, nv - nv @ Ri @ nv, nv)
    L = L_bar + G @ nv @ Ri
    np.testing.assert_allclose(L, m.K, rtol=1e-8, atol=1e-10)
    d = model_design(m)
    assert d.domain == "continuous"
    np.testing.assert_allclose(d.predictor_gain, m.K, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(d.predictor_gain, L, rtol=1e-8, atol=1e-10)
    # the printed Kest matches to the 4 significant digits the model file's K carries
    kest = np.array([-2.9928, -2.9504, 16.3689, -15.2789, -3.6738, 2.2074, -12.8844])
    np.testing.assert_allclose(d.predictor_gain[:, 0], kest, rtol=5e-4)


def test_continuous_design_against_control_lqe_with_process_noise() -> None:
    """A continuous design with a real (non-innovations) noise against control.lqe."""
    m = seed_model("seed000_linsys1_continuous")
    Q = np.diag(np.linspace(1.0, 7.0, 7))
    R = np.array([[2.0]])
    L, P, _ = control.lqe(m.A, np.eye(7), m.C, Q, R)
    d = care_design(m.A, m.C, np.eye(7), Q, R)
    np.testing.assert_allclose(d.P, P, rtol=1e-7, atol=1e-10 * np.abs(P).max())
    np.testing.assert_allclose(d.predictor_gain, L, rtol=1e-7, atol=1e-10 * np.abs(L).max())


def test_unstabilisable_design_names_the_ranks() -> None:
    A = np.diag([1.5, 0.5])
    C = np.array([[0.0, 1.0]])   # the unstable mode is not observed
    with pytest.raises(ValueError, match=r"observability rank 1/2"):
        dare_design(A, C, np.eye(2), np.eye(2), np.eye(1))


def test_psd_sqrt_of_a_singular_covariance() -> None:
    v = np.array([[1.0], [2.0], [-1.0]])
    M = v @ v.T
    L = psd_sqrt(M)
    np.testing.assert_allclose(L @ L.T, M, atol=1e-12)


def test_sampled_continuous_innovations_model_approaches_the_continuous_gain() -> None:
    """ZOH + Van Loan sampling (correlated N_d = Gamma G N / Ts) then the DARE: the discrete predictor
    gain per second, Kp / Ts, tends to the continuous K as Ts -> 0 (first order in Ts)."""
    m = seed_model("seed000_linsys1_continuous")
    errors = []
    for Ts in (2e-4, 5e-5):
        d = system_design(discrete_system(m, Ts))
        errors.append(np.abs(d.predictor_gain / Ts - m.K).max() / np.abs(m.K).max())
    assert errors[1] < 0.03
    assert 2.5 < errors[0] / errors[1] < 6.0     # ~4x smaller for a 4x smaller Ts
