"""ssest against known truth: random stable systems, 20 dB SNR output noise, 4000 samples.

Acceptance: with the tool's own order choice over 1:10 the order is the true one (or one
more), the frequency response is within 3 % (relative 2-norm, 512 points on [0, pi]) and
the model is stable; continuous models also recover the continuous poles within 2 %.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm, logm
from scipy.optimize import linear_sum_assignment
from scipy.signal import cont2discrete
from ss_truth import frf, frf_error, oe_record, random_stable_system

from kf_estimator.data.dataset import IOData
from kf_estimator.identification.ssest import ssest
from kf_estimator.model.discretise import discretise

W = np.linspace(0.0, np.pi, 512)
N = 4000

DISCRETE_CASES = [  # (seed, n, m, p)
    (11, 2, 1, 1), (12, 4, 1, 1), (13, 6, 1, 1), (14, 8, 1, 1), (15, 3, 2, 2), (16, 5, 2, 2),
]
CONTINUOUS_CASES = [(21, 2, 1, 1), (22, 4, 1, 1), (23, 3, 2, 2)]


def _check_order(res, n: int) -> None:
    chosen = res.criteria["chosen_order"]
    table = [(r["order"], round(r["aic"], 1)) for r in res.criteria["orders"]]
    assert chosen in (n, n + 1), f"true order {n}, chosen {chosen}; AIC table {table}"
    assert [r["order"] for r in res.criteria["orders"]] == list(range(1, 11))


@pytest.mark.parametrize("seed,n,m,p", DISCRETE_CASES)
def test_discrete_order_and_frequency_response(seed, n, m, p):
    rng = np.random.default_rng(seed)
    A, B, C = random_stable_system(rng, n, m, p)
    u, y, _ = oe_record(rng, A, B, C, N)
    res = ssest(IOData(u=u, y=y, Ts=1.0), range(1, 11))
    _check_order(res, n)
    M = res.model
    err = frf_error(frf(M.A, M.B, M.C, M.D, W), frf(A, B, C, np.zeros((p, m)), W))
    assert err < 0.03, f"FRF error {100 * err:.2f} % (n={n}, m={m}, p={p})"
    assert np.max(np.abs(np.linalg.eigvals(M.A))) < 1.0
    assert np.max(np.abs(np.linalg.eigvals(M.A - M.K @ M.C))) < 1.0
    assert M.provenance["chosen_order"] == res.criteria["chosen_order"]
    assert res.covariance.shape == (len(res.theta),) * 2 and np.all(np.isfinite(res.std))


def _continuous_truth(rng, n, m, p, Ts):
    """Continuous (A, B, C) whose ZOH sampling at Ts is a random well-conditioned discrete system."""
    while True:
        Ad, Bd, C = random_stable_system(rng, n, m, p, rmin=0.5, rmax=0.95)
        lam = np.linalg.eigvals(Ad)
        if not np.any((np.abs(lam.imag) < 1e-9) & (lam.real < 0)):
            break
    Ac = np.real(logm(Ad)) / Ts
    Gamma = np.linalg.solve(Ac, expm(Ac * Ts) - np.eye(n))  # int_0^Ts e^{A t} dt
    Bc = np.linalg.solve(Gamma, Bd)
    return Ac, Bc, C


@pytest.mark.parametrize("seed,n,m,p", CONTINUOUS_CASES)
def test_continuous_poles_and_frequency_response(seed, n, m, p):
    Ts = 0.05
    rng = np.random.default_rng(seed)
    Ac, Bc, C = _continuous_truth(rng, n, m, p, Ts)
    Ad, Bd, Cd, Dd, _ = cont2discrete((Ac, Bc, C, np.zeros((p, m))), Ts, method="zoh")
    u, y, yc = oe_record(rng, Ad, Bd, Cd, N)
    res = ssest(IOData(u=u, y=y, Ts=Ts), range(1, 11), domain="continuous")
    _check_order(res, n)
    M = res.model
    assert M.Ts is None and np.all(np.linalg.eigvals(M.A).real < 0)
    Md = discretise(M, Ts)
    err = frf_error(frf(Md.A, Md.B, Md.C, Md.D, W), frf(Ad, Bd, Cd, Dd, W))
    assert err < 0.03, f"FRF error {100 * err:.2f} %"
    true, est = np.linalg.eigvals(Ac), np.linalg.eigvals(M.A)
    cost = np.abs(true[:, None] - est[None, :]) / np.abs(true[:, None])
    rows, cols = linear_sum_assignment(cost)
    assert cost[rows, cols].max() < 0.02, f"poles {np.round(true, 3)} vs {np.round(est, 3)}"
    # noise spectral density = discrete innovation variance x Ts (white output noise here)
    noise_var = np.var(y - yc, axis=0)
    assert np.allclose(np.diag(M.noise_variance), noise_var * Ts, rtol=0.1)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_simulation_focus_is_consistent_under_coloured_output_noise(seed):
    """Order-2 truth plus a low-frequency AR(1) output disturbance (pole 0.97, not in the plant):
    an order-2 innovations model cannot describe that noise, so the prediction-focus fit is
    biased, while the output-error (simulation-focus) fit recovers G within 3 %; its noise model
    K is then fitted with A, B, C, D held and predicts better than the simulator (K = 0)."""
    from scipy.signal import lfilter

    from kf_estimator.identification.simulate import filter_states, residuals

    rng = np.random.default_rng(seed)
    A, B, C = random_stable_system(rng, 2, 1, 1, rmin=0.5, rmax=0.9)
    u = rng.normal(size=(N, 1))
    yc = filter_states(A, B, u) @ C.T
    v = lfilter([1.0], [1.0, -0.97], rng.normal(size=N))
    y = yc + (0.5 * yc.std() / v.std() * v)[:, None]
    data = IOData(u=u, y=y, Ts=1.0)
    G = frf(A, B, C, np.zeros((1, 1)), W)
    err = {}
    for focus in ("prediction", "simulation"):
        M = ssest(data, 2, focus=focus, initial_state="estimate").model
        err[focus] = frf_error(frf(M.A, M.B, M.C, M.D, W), G)
        assert M.provenance["fit_focus"] == focus
    assert err["simulation"] < 0.03, f"simulation focus FRF error {100 * err['simulation']:.2f} %"
    assert err["simulation"] < 0.5 * err["prediction"], err
    assert np.any(M.K != 0) and np.max(np.abs(np.linalg.eigvals(M.A - M.K @ M.C))) < 1.0
    e_k = residuals(M, u, y)
    e_0 = residuals(M.with_changes(K=np.zeros_like(M.K)), u, y)
    assert np.mean(e_k ** 2) < 0.8 * np.mean(e_0 ** 2)
