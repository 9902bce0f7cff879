"""ARX / ARMAX / OE / BJ estimation and the idpoly -> innovations state-space conversion."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import toeplitz
from scipy.signal import lfilter

from kf_estimator.data.dataset import IOData
from kf_estimator.identification.errors import IdentificationError
from kf_estimator.identification.polynomial import estimate
from kf_estimator.identification.polyss import Polynomials, poly_to_ss, polyval_qinv
from kf_estimator.identification.simulate import residuals

TS = 0.1
A_TRUE = np.array([1.0, -1.5, 0.7])
B_TRUE = np.array([0.0, 1.0, 0.5])          # nk = 1, nb = 2
C_TRUE = np.array([1.0, 0.5, 0.2])
D_TRUE = np.array([1.0, -0.8])
F_TRUE = np.array([1.0, -1.2, 0.5])


def _data(y: np.ndarray, u: np.ndarray) -> IOData:
    return IOData(u=u, y=y, Ts=TS)


def _signals(N: int, seed: int, noise: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.standard_normal(N), noise * rng.standard_normal(N)


def test_arx_equals_independent_least_squares_oracle():
    u, e = _signals(3000, 1)
    y = lfilter(B_TRUE, A_TRUE, u) + lfilter([1.0], A_TRUE, e)
    res = estimate(_data(y, u), "arx", [2, 2, 1])
    # oracle: regression from Toeplitz matrices of the zero-padded signals, numpy lstsq
    N = len(y)
    Ty = toeplitz(np.r_[0.0, y[:-1]], np.zeros(2))          # columns y(t-1), y(t-2)
    Tu = toeplitz(np.r_[0.0, u[:-1]], np.zeros(2))          # columns u(t-1), u(t-2)
    Phi = np.hstack([-Ty, Tu])
    oracle = np.linalg.lstsq(Phi, y, rcond=None)[0]
    assert Phi.shape == (N, 4)
    np.testing.assert_allclose(res.theta, oracle, rtol=0, atol=1e-12)
    assert res.theta_names == ["a1", "a2", "b1", "b2"]
    np.testing.assert_allclose(res.theta, np.r_[A_TRUE[1:], B_TRUE[1:]], atol=0.02)


def test_arx_noise_free_recovers_truth_exactly_and_delay():
    u, _ = _signals(400, 2)
    B = np.array([0.0, 0.0, 0.0, 0.4, -0.2])   # nk = 3
    y = lfilter(B, A_TRUE, u)
    res = estimate(_data(y, u), "arx", [2, 2, 3])
    np.testing.assert_allclose(res.theta, [-1.5, 0.7, 0.4, -0.2], atol=1e-10)
    assert res.model.polynomial["nk"] == 3
    np.testing.assert_allclose(res.model.polynomial["B"], B, atol=1e-10)


def test_arx_reported_std_matches_spread_over_noise_seeds():
    """The covariance lambda (J'J)^-1 predicts the seed-to-seed spread (30 seeds, +-40 %)."""
    est, std = [], []
    for s in range(30):
        u, e = _signals(600, 100 + s)
        y = lfilter(B_TRUE, A_TRUE, u) + lfilter([1.0], A_TRUE, e)
        r = estimate(_data(y, u), "arx", [2, 2, 1])
        est.append(r.theta)
        std.append(r.std)
    ratio = np.std(est, axis=0, ddof=1) / np.mean(std, axis=0)
    assert np.all((ratio > 0.6) & (ratio < 1.4)), ratio


# tolerances: |estimate - truth| <= 4 reported std and <= 0.03 absolute (N = 4000, noise 0.3)
@pytest.mark.parametrize("method,orders,truth,make_y", [
    ("armax", [2, 2, 2, 1], np.r_[A_TRUE[1:], B_TRUE[1:], C_TRUE[1:]],
     lambda u, e: lfilter(B_TRUE, A_TRUE, u) + lfilter(C_TRUE, A_TRUE, e)),
    ("oe", [2, 2, 1], np.r_[B_TRUE[1:], F_TRUE[1:]],
     lambda u, e: lfilter(B_TRUE, F_TRUE, u) + e),
    ("bj", [2, 2, 1, 2, 1], np.r_[B_TRUE[1:], C_TRUE[1:], D_TRUE[1:], F_TRUE[1:]],
     lambda u, e: lfilter(B_TRUE, F_TRUE, u) + lfilter(C_TRUE, D_TRUE, e)),
])
def test_pem_methods_recover_true_polynomials(method, orders, truth, make_y):
    u, e = _signals(4000, 7)
    y = make_y(u, e)
    res = estimate(_data(y, u), method, orders)
    err = np.abs(res.theta - truth)
    assert np.all(err <= 4 * res.std), (res.theta, truth, res.std)
    assert np.all(err <= 0.03), err
    # the reported noise variance is the innovation variance 0.09
    assert res.criteria["noise_variance"] == pytest.approx(0.09, rel=0.06)
    # the state-space model's own predictor gives the same prediction errors
    e_ss = residuals(res.model, u.reshape(-1, 1), y.reshape(-1, 1))[:, 0]
    np.testing.assert_allclose(e_ss, res.residuals[:, 0], atol=1e-9)


def _ss_tf(model, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """G(z), H(z) of an innovations model: C (zI - A)^-1 [B K] + [D 1]."""
    n = model.n
    G, H = [], []
    for zk in z:
        X = np.linalg.solve(zk * np.eye(n) - model.A, np.hstack([model.B, model.K]))
        g, h = (model.C @ X)[0]
        G.append(g + model.D[0, 0])
        H.append(h + 1.0)
    return np.array(G), np.array(H)


@pytest.mark.parametrize("poly", [
    Polynomials(A=A_TRUE, B=B_TRUE, C=[1.0], D=[1.0], F=[1.0], Ts=TS, nk=1),               # ARX
    Polynomials(A=A_TRUE, B=[0.3, 1.0, 0.5], C=C_TRUE, D=[1.0], F=[1.0], Ts=TS, nk=0),     # ARMAX, nk = 0
    Polynomials(A=[1.0], B=B_TRUE, C=[1.0], D=[1.0], F=F_TRUE, Ts=TS, nk=1),               # OE
    # the seed-000 Box-Jenkins model sysBJ (nb = nf = 5, nc = nd = 3, nk = 1)
    Polynomials(A=[1.0], B=[0, 0.8549, -1.104, 0.4614, 0.3785, -0.5058], C=[1, 0.9427, 0.818, 0.2944],
                D=[1, -1.404, 1.054, -0.5757], F=[1, -1.781, 1.009, 0.3544, -0.987, 0.4076], Ts=0.005, nk=1),
    Polynomials(A=A_TRUE, B=[0, 0, 0.4, 0.1], C=C_TRUE, D=D_TRUE, F=F_TRUE, Ts=TS, nk=2),  # everything
])
def test_idss_conversion_keeps_G_and_H(poly):
    model = poly_to_ss(poly, 0.5)
    z = np.exp(1j * np.linspace(1e-3, np.pi, 200))
    G, H = _ss_tf(model, z)
    G_ref = polyval_qinv(poly.B, z) / (polyval_qinv(poly.A, z) * polyval_qinv(poly.F, z))
    H_ref = polyval_qinv(poly.C, z) / (polyval_qinv(poly.A, z) * polyval_qinv(poly.D, z))
    np.testing.assert_allclose(G, G_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(H, H_ref, rtol=1e-9, atol=1e-9)
    assert model.Ts == poly.Ts and model.noise_variance[0, 0] == 0.5


def test_bj_state_dimension_matches_matlab_for_seed_000_orders():
    """MATLAB's idss(sysBJ) has 8 states (5 for B/F + 3 for C/D); so does ours."""
    poly = Polynomials(A=[1.0], B=[0, 0.8549, -1.104, 0.4614, 0.3785, -0.5058], C=[1, 0.9427, 0.818, 0.2944],
                       D=[1, -1.404, 1.054, -0.5757], F=[1, -1.781, 1.009, 0.3544, -0.987, 0.4076], Ts=0.005, nk=1)
    assert poly_to_ss(poly).n == 8


def test_bad_orders_and_data_are_reported():
    u, e = _signals(200, 3)
    with pytest.raises(IdentificationError, match=r"armax orders: expected 4 non-negative integers \[na nb nc nk\]"):
        estimate(_data(u + e, u), "armax", [2, 2, 1])
    with pytest.raises(IdentificationError, match="expected one of"):
        estimate(_data(u + e, u), "narx", [1, 1, 1])
    with pytest.raises(IdentificationError, match="single-input single-output"):
        estimate(IOData(u=np.c_[u, u], y=u, Ts=TS), "arx", [1, 1, 1])


def test_bj_recovers_the_seed_000_box_jenkins_model():
    """The seed's sysBJ (nb = nf = 5, nc = nd = 3, nk = 1, noise variance ~0.8) as truth,
    white-noise torque, 8000 samples: every coefficient within 4 reported std. (With 2000
    samples this order has a spurious lower-cost minimum with a near pole-zero cancellation.)"""
    B = [0, 0.8549, -1.104, 0.4614, 0.3785, -0.5058]
    C = [1, 0.9427, 0.818, 0.2944]
    D = [1, -1.404, 1.054, -0.5757]
    F = [1, -1.781, 1.009, 0.3544, -0.987, 0.4076]
    rng = np.random.default_rng(0)
    N = 8000
    u, e = rng.standard_normal(N), np.sqrt(0.8) * rng.standard_normal(N)
    y = lfilter(B, F, u) + lfilter(C, D, e)
    res = estimate(IOData(u=u, y=y, Ts=0.005), "bj", [5, 3, 3, 5, 1])
    truth = np.r_[B[1:], C[1:], D[1:], F[1:]]
    assert np.all(np.abs(res.theta - truth) <= 4 * res.std), (res.theta - truth) / res.std
    assert res.criteria["noise_variance"] == pytest.approx(0.8, rel=0.05)
    assert res.model.n == 8
