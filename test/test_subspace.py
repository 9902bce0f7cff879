"""Simulation / prediction helpers, subspace step, PEM covariance and ssest input checks."""
from __future__ import annotations

import control as ct
import numpy as np
import pytest
from scipy.signal import dlsim
from ss_truth import oe_record, random_stable_system

from kf_estimator.data.dataset import IOData
from kf_estimator.identification.errors import IdentificationError
from kf_estimator.identification.simulate import (
    estimate_initial_state,
    predict,
    predictor_matrices,
    residuals,
    simulate,
)
from kf_estimator.identification.ssest import ssest
from kf_estimator.identification.subspace import Subspace, reflect_unstable
from kf_estimator.model.statespace import StateSpaceModel


def _innovations_system(seed: int):
    rng = np.random.default_rng(seed)
    A, B, C = random_stable_system(rng, 4, 2, 2)
    K = 0.2 * rng.normal(size=(4, 2))
    while np.max(np.abs(np.linalg.eigvals(A - K @ C))) >= 0.95:
        K *= 0.5
    return rng, A, B, C, K


def test_simulate_matches_dlsim_and_c2d():
    rng, A, B, C, K = _innovations_system(1)
    model = StateSpaceModel(A, B, C, np.zeros((2, 2)), Ts=0.1, K=K, noise_variance=np.eye(2))
    u, x0 = rng.normal(size=(500, 2)), rng.normal(size=4)
    _, y_ref, _ = dlsim((A, B, C, np.zeros((2, 2)), 0.1), u, x0=x0)
    assert np.allclose(simulate(model, u, x0), y_ref, atol=1e-10)
    assert np.allclose(predict(model, u, y_ref, np.inf, x0=x0), y_ref, atol=1e-10)
    mc = StateSpaceModel(np.array([[0.0, 1.0], [-4.0, -0.4]]), np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]]),
                         np.zeros((1, 1)), K=np.array([[0.5], [0.2]]), noise_variance=[[0.01]])
    sd = ct.c2d(ct.ss(mc.A, mc.B, mc.C, mc.D), 0.05)
    uc = rng.normal(size=(300, 1))
    _, yc_ref, _ = dlsim((sd.A, sd.B, sd.C, sd.D, 0.05), uc)
    assert np.allclose(simulate(mc, uc, Ts=0.05), yc_ref, atol=1e-10)
    with pytest.raises(ValueError, match="Ts"):
        simulate(mc, uc)


def test_residuals_recover_innovations_and_k_step_prediction():
    rng, A, B, C, K = _innovations_system(2)
    N = 400
    u, e, x = rng.normal(size=(N, 2)), rng.normal(size=(N, 2)), rng.normal(size=4)
    x0 = x.copy()
    y = np.zeros((N, 2))
    for t in range(N):
        y[t] = C @ x + e[t]
        x = A @ x + B @ u[t] + K @ e[t]
    model = StateSpaceModel(A, B, C, np.zeros((2, 2)), Ts=1.0, K=K, noise_variance=np.eye(2))
    assert np.allclose(residuals(model, u, y, x0=x0), e, atol=1e-9)
    # k-step prediction against an explicit loop: one-step states, then k-1 open-loop steps
    xs, X1 = x0.copy(), []
    for t in range(N):
        X1.append(xs.copy())
        xs = (A - K @ C) @ xs + B @ u[t] + K @ y[t]
    k = 5
    yk = predict(model, u, y, k, x0=x0)
    for t in (k, 57, N - 1):
        xx = X1[t - k + 1]
        for j in range(t - k + 1, t):
            xx = A @ xx + B @ u[j]
        assert np.allclose(yk[t], C @ xx, atol=1e-9)
    # the initial state is recovered from noise-free simulated data
    ys = simulate(model, u, x0)
    assert np.allclose(estimate_initial_state(model, u, ys), x0, atol=1e-6)


def test_predictor_of_a_process_noise_model_matches_python_control_dlqe():
    rng, A, B, C, _ = _innovations_system(3)
    Q, R = np.diag([0.3, 0.1, 0.2, 0.05]), np.diag([0.5, 0.2])
    model = StateSpaceModel(A=A, B=B, C=C, D=np.zeros((2, B.shape[1])), Ts=1.0, Q=Q, R=R)
    K = predictor_matrices(model)[4]
    L, P, _ = ct.dlqe(A, np.eye(4), C, Q, R)  # x(k+1) = A x + B u + L (y - C x): the predictor gain
    assert np.allclose(K, L, atol=1e-8)


def test_subspace_recovers_noise_free_system_and_order_gap():
    rng = np.random.default_rng(4)
    A, B, C = random_stable_system(rng, 4, 1, 1)
    u, _, y = oe_record(rng, A, B, C, 1500)
    sub = Subspace(u, y, (10, 20, 20))
    sv = sub.singular_values
    assert sv[3] > 0.99 and sv[4] < 1e-3  # canonical correlations: 4 ones, then nothing
    sm = sub.model(4)
    assert np.allclose(np.sort_complex(np.linalg.eigvals(sm.A)), np.sort_complex(np.linalg.eigvals(A)), atol=1e-6)
    true = ct.ss(A, B, C, 0, 1).dcgain()
    assert np.isclose(ct.ss(sm.A, sm.B, sm.C, sm.D, 1).dcgain(), true, rtol=1e-6)


def test_reflect_unstable_moves_only_the_offending_poles():
    A = np.diag([1.05, 0.5])
    A[0, 1] = 0.3
    As, moved = reflect_unstable(A)
    lam = np.sort(np.linalg.eigvals(As).real)
    assert moved == 1 and np.allclose(lam, [0.5, 1 / 1.05])


def test_pem_covariance_matches_monte_carlo_spread():
    """First-order system: the pole A[0,0] is similarity-invariant; its predicted std ~ the spread."""
    a, b, poles, stds = 0.8, 0.5, [], []
    for seed in range(25):
        rng = np.random.default_rng(100 + seed)
        u = rng.choice([-1.0, 1.0], size=(800, 1))
        _, yc, _ = dlsim((np.array([[a]]), np.array([[b]]), np.array([[1.0]]), np.zeros((1, 1)), 1.0), u)
        y = yc + 0.3 * rng.normal(size=yc.shape)
        res = ssest(IOData(u=u, y=y, Ts=1.0), 1)
        poles.append(res.model.A[0, 0])
        stds.append(res.std[0])
        model = res.rebuild(res.theta)
        assert np.allclose(model.A, res.model.A) and np.allclose(model.K, res.model.K)
    ratio = np.mean(stds) / np.std(poles, ddof=1)
    assert 0.6 < ratio < 1.6, (np.mean(stds), np.std(poles, ddof=1))
    assert abs(np.mean(poles) - a) < 3 * np.std(poles) / np.sqrt(len(poles)) + 1e-3


def test_bad_inputs_raise_clear_errors():
    rng = np.random.default_rng(5)
    A, B, C = random_stable_system(rng, 2, 1, 1)
    u, y, _ = oe_record(rng, A, B, C, 300)
    y_nan = y.copy()
    y_nan[17] = np.nan
    with pytest.raises(IdentificationError, match="NaN.*index 17"):
        ssest(IOData(u=u, y=y_nan, Ts=1.0), 2)
    with pytest.raises(IdentificationError, match=r"order 60 .*300"):
        ssest(IOData(u=u, y=y, Ts=1.0), 60)
    with pytest.raises(IdentificationError, match=r"no asked order fits.*order 60 .*300"):
        ssest(IOData(u=u, y=y, Ts=1.0), [60, 61])
    t = np.arange(300)
    u_sine = np.sin(0.3 * t).reshape(-1, 1)  # persistently exciting of order 2 only
    _, y_sine, _ = dlsim((A, B, C, np.zeros((1, 1)), 1.0), u_sine)
    with pytest.raises(IdentificationError, match="persistently exciting"):
        ssest(IOData(u=u_sine, y=y_sine, Ts=1.0), 3)
    with pytest.raises(IdentificationError, match="domain"):
        ssest(IOData(u=u, y=y, Ts=1.0), 2, domain="sampled")


def test_sample_innovations_equals_discretise_then_dare():
    """One augmented exponential gives the same predictor as discretise (ZOH + Van Loan) + DARE."""
    from kf_estimator.identification.pem_ss import sample_innovations
    rng = np.random.default_rng(11)
    A = rng.normal(size=(5, 5))
    A -= (np.max(np.linalg.eigvals(A).real) + 0.5) * np.eye(5)
    B, C, K = rng.normal(size=(5, 2)), rng.normal(size=(2, 5)), rng.normal(size=(5, 2))
    Lam = np.array([[2.0, 0.3], [0.3, 1.0]])
    model = StateSpaceModel(A=A, B=B, C=C, D=np.zeros((2, 2)), K=K, noise_variance=Lam)
    Ad, Bd, _, _, Kd = predictor_matrices(model, 0.1)
    a, b, k = sample_innovations(A, B, C, K, Lam, 0.1)
    np.testing.assert_allclose(a, Ad, atol=1e-12)
    np.testing.assert_allclose(b, Bd, atol=1e-12)
    np.testing.assert_allclose(k, Kd, atol=1e-10)


def _order4_record(seed: int, N: int = 1500, x0_scale: float = 0.0):
    rng = np.random.default_rng(seed)
    A, B, C = random_stable_system(rng, 4, 1, 1)
    u = rng.choice([-1.0, 1.0], size=(N, 1))
    x0 = x0_scale * rng.normal(size=4)
    _, yc, _ = dlsim((A, B, C, np.zeros((1, 1)), 1.0), u, x0=x0)
    return IOData(u=u, y=yc.reshape(N, 1) + 0.05 * yc.std() * rng.normal(size=(N, 1)), Ts=1.0)


def test_pem_budget_keeps_the_best_parameters_and_says_so(monkeypatch):
    import itertools
    import types

    from kf_estimator.identification import pem_ss
    data = _order4_record(5)
    sm = Subspace(data.u, data.y, (10, 20, 20)).model(4)
    Ac, Bc, Kc, _ = pem_ss.d2c(sm.A, sm.B, sm.K, 1.0)   # continuous start (units per second, Ts = 1 s)
    args = (Ac, Bc, sm.C, sm.D, Kc, data.u, data.y, 1.0)
    full = pem_ss.pem(*args, pem_ss.PemOptions(domain="continuous"), noise_variance=sm.noise_variance)
    clock = itertools.count(0.0, 1e-3)   # a fake wall clock: 1 ms per reading (deterministic)
    monkeypatch.setattr(pem_ss, "time", types.SimpleNamespace(perf_counter=lambda: next(clock)))
    cut = pem_ss.pem(*args, pem_ss.PemOptions(domain="continuous", budget_seconds=0.02),
                     noise_variance=sm.noise_variance)
    assert cut.budget_hit and not full.budget_hit
    assert any("stopped at budget" in n for n in cut.notes)
    # about 20 evaluations within the budget, then one Jacobian (d + 1) for the covariance
    assert cut.evaluations < full.evaluations
    loss = lambda f: float(np.sum(f.residuals ** 2))  # noqa: E731
    start = StateSpaceModel(A=Ac, B=Bc, C=sm.C, D=sm.D, K=Kc, noise_variance=sm.noise_variance)
    assert loss(full) <= loss(cut) * (1 + 1e-9)
    assert loss(cut) <= float(np.sum(residuals(start, data.u, data.y, Ts=1.0) ** 2)) * (1 + 1e-9)
    assert np.all(np.isfinite(np.diag(cut.covariance)))


def test_auto_initial_state_estimates_x0_only_for_a_record_that_starts_in_motion():
    at_rest = ssest(_order4_record(6), 4)
    moving = ssest(_order4_record(6, x0_scale=30.0), 4)
    assert at_rest.model.provenance["initial_state"] == "zero"
    assert moving.model.provenance["initial_state"] == "estimate"
    assert moving.model.provenance["initial_state_option"] == "auto"
    row = moving.criteria["orders"][0]
    assert row["aic_estimated_x0"] < row["aic_zero_x0"]


def test_pem_fixed_matrices_stay_at_their_start_values():
    """fixed=("K",) with K = 0 is output error (K stays 0, A, B, C move); fixed=("A", "B", "C", "D")
    moves only K, and lowers the one-step loss below that of the simulator it starts from."""
    from kf_estimator.identification.pem_ss import PemOptions, pem

    rng = np.random.default_rng(8)
    A, B, C = random_stable_system(rng, 3, 1, 1)
    u, y, _ = oe_record(rng, A, B, C, 1500)
    sm = Subspace(u, y, (10, 20, 20)).model(3)
    K0 = np.zeros_like(sm.K)
    oe = pem(sm.A, sm.B, sm.C, sm.D, K0, u, y, 1.0, PemOptions(fixed=("K",)))
    assert np.all(oe.K == 0) and not np.allclose(oe.A, sm.A)
    assert np.mean(oe.residuals ** 2) < np.mean(residuals(
        StateSpaceModel(A=sm.A, B=sm.B, C=sm.C, D=sm.D, Ts=1.0, K=K0, noise_variance=np.eye(1)), u, y) ** 2)
    nk = pem(oe.A, oe.B, oe.C, oe.D, K0, u, y, 1.0, PemOptions(fixed=("A", "B", "C", "D")))

    def markov(f):  # realisation-independent: D, C B, C A B, ... (pem returns its scaled state basis)
        return [f.D] + [f.C @ np.linalg.matrix_power(f.A, k) @ f.B for k in range(8)]

    np.testing.assert_allclose(np.concatenate(markov(nk)), np.concatenate(markov(oe)), rtol=1e-9, atol=1e-12)
    assert np.any(nk.K != 0)
    assert np.mean(nk.residuals ** 2) <= np.mean(oe.residuals ** 2)
    with pytest.raises(IdentificationError, match="fixed: matrix names"):
        pem(sm.A, sm.B, sm.C, sm.D, K0, u, y, 1.0, PemOptions(fixed=("Q",)))


@pytest.mark.parametrize("initial_state", ["zero", "estimate"])
@pytest.mark.parametrize("feedthrough", [True, False])
def test_pem_sensitivity_jacobian_matches_central_differences(initial_state, feedthrough):
    from kf_estimator.identification import pem_ss

    rng, A, B, C, K = _innovations_system(7)
    n, m, p, N = 4, 2, 2, 300
    D = 0.5 * rng.normal(size=(p, m)) if feedthrough else np.zeros((p, m))
    u, y = rng.normal(size=(N, m)), rng.normal(size=(N, p))
    opts = pem_ss.PemOptions(feedthrough=feedthrough, initial_state=initial_state)
    prob = pem_ss._Problem((A, B, C, D, K), u, y, 1.0, opts, None)
    theta = prob.theta0 + 1e-3 * rng.normal(size=prob.theta0.size)
    J = prob.jacobian(prob.unpack(theta))
    E, x0, _, _ = prob.errors(prob.unpack(theta))

    def errors_x0_held(th):  # the errors with the initial state held at its value at theta
        A_, B_, C_, D_, K_ = prob.unpack(th)
        X = pem_ss.filter_states(A_ - K_ @ C_, np.hstack([B_ - K_ @ D_, K_]), prob.z, x0)
        return (prob.ys - X @ C_.T - prob.us @ D_.T).ravel()

    h = 1e-6
    Jd = np.column_stack([(errors_x0_held(theta + h * e) - errors_x0_held(theta - h * e)) / (2 * h)
                          for e in np.eye(theta.size)])
    if initial_state == "estimate":  # variable projection: orthogonal to the free responses
        A_, _, C_, _, K_ = prob.unpack(theta)
        Phi = pem_ss.free_response(A_ - K_ @ C_, C_, N).reshape(N * p, n)
        Jd = Jd - Phi @ np.linalg.lstsq(Phi, Jd, rcond=None)[0]
    assert J.shape == (N * p, theta.size)
    assert np.allclose(E.ravel(), errors_x0_held(theta))
    assert np.max(np.abs(J - Jd)) < 1e-6 * np.max(np.abs(Jd))
