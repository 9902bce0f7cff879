"""Particle filter: close to the exact KF on linear-Gaussian models, reproducible, correct resampling."""
from __future__ import annotations

import time

import numpy as np
import pytest
from estimator_cases import correlated_model, seed_model, simulate, simulate_model, uncorrelated_model

from kf_estimator.estimators import KalmanFilter, ParticleFilter, run
from kf_estimator.estimators.common import discrete_system
from kf_estimator.estimators.particle import CloudMoments, systematic_resample

NOISE_MODELS = {"correlated": correlated_model, "uncorrelated": uncorrelated_model,
                "uncorrelated, 1 output": lambda: uncorrelated_model(1)}


@pytest.mark.parametrize("noise", list(NOISE_MODELS))
def test_pf_tracks_the_kalman_posterior_on_a_linear_gaussian_model(noise: str) -> None:
    """5000 particles, 500 steps, 3 states; correlated noise (2 outputs) and independent noise
    (2 outputs, 1 output: there the prediction propagates the particles' draw, see correct).

    Tolerance: the Monte-Carlo error of a weighted mean is about sqrt(P / ESS) with ESS >= N/2 = 2500
    (resampling below that), i.e. ~0.02 posterior std; resampling noise carried over steps inflates it
    a few times. We require the RMS of (x_pf - x_kf) / sqrt(P_kf) over all states and steps below 0.1
    (5x that single-step error), every single value below 1.5 posterior std (1500 comparisons), and the
    PF's covariance to average within 3% of the KF's (relative MC error of a variance ~ sqrt(2 / ESS)).
    Measured on seeds 0-2: RMS 0.03-0.04, max 0.3-0.65, covariance ratio 0.997-1.002.
    """
    m = NOISE_MODELS[noise]()
    u, y, _ = simulate_model(m, 500, seed=31)
    kf = run(KalmanFilter(m, freeze_tol=0.0), u, y)
    est = ParticleFilter(m, particles=5000, seed=0)
    pf = run(est, u, y)
    z = (pf.x - kf.x) / np.sqrt(kf.P_diag)
    assert np.sqrt(np.mean(z ** 2)) < 0.1
    assert np.abs(z).max() < 1.5
    assert abs(np.mean(pf.P_diag / kf.P_diag) - 1.0) < 0.03
    assert 0 < est.resamples < 500
    np.testing.assert_allclose(pf.y_pred, kf.y_pred, rtol=0, atol=0.2 * np.sqrt(kf.S_diag.max()))
    # the corrected output of the linear measurement: C x(k|k) + D u(k)
    np.testing.assert_allclose(pf.y_corr, pf.x @ m.C.T + u @ m.D.T, rtol=1e-9, atol=1e-12)


def test_optimal_proposal_on_the_badly_scaled_continuous_model() -> None:
    """seed000_linsys1 sampled at 5 ms (issue 8): correlated noise, A - G N R^-1 C has spectral
    radius 7.3. Known truth, 1000 steps: with the optimal proposal (the default) 1000 particles
    reach the KF's RMSE within 10 % on every state (Monte-Carlo error: measured 1.006-1.046 x on
    seeds 0-2) and its NIS mean within 5 %, without a reset. (The bootstrap proposal, not
    checked here because its failure depends on the random draws, diverges on most seeds:
    measured NIS > 100 on 33 %, 0 %, 72 %, 33 % of the steps and 2, 0, 4, 2 guard resets on seeds 0-3.)"""
    m = seed_model("seed000_linsys1_continuous")
    s = discrete_system(m, 0.005)
    u, y, X = simulate(s.A, s.B, s.C, s.D, s.G, s.Q, s.R, s.N, 1000, seed=0, u_std=0.1)
    kf = run(KalmanFilter(m, 0.005, freeze_tol=0.0), u, y)
    est = ParticleFilter(m, 0.005, particles=1000, seed=0)
    assert est.proposal == "optimal"
    pf = run(est, u, y)
    rmse = {name: np.sqrt(np.mean((tr.x[100:] - X[100:]) ** 2, axis=0)) for name, tr in (("kf", kf), ("pf", pf))}
    assert np.all(rmse["pf"] < 1.10 * rmse["kf"]), rmse["pf"] / rmse["kf"]
    assert abs(np.mean(pf.nis[100:]) / np.mean(kf.nis[100:]) - 1.0) < 0.05
    assert est.health.resets == 0


def test_pf_on_the_seed000_innovations_model_runs_the_model_predictor() -> None:
    """Innovations noise (w = v = e): given v_i each particle's process noise is known, so the particles
    converge on the KF's x(k|k-1) from a small initial spread."""
    m = seed_model("seed000_linsys2")
    u, y, _ = simulate_model(m, 600, seed=2, u_std=20.0)
    P0 = 1e-6 * np.eye(7)
    kf = run(KalmanFilter(m, P0=P0, freeze_tol=0.0), u, y)
    pf = run(ParticleFilter(m, particles=1000, seed=1, P0=P0), u, y)
    err = pf.y_pred[300:] - kf.y_pred[300:]
    assert np.sqrt(np.mean(err ** 2)) < 0.05 * np.sqrt(m.noise_variance[0, 0])


@pytest.mark.parametrize("resampled_before", [False, True], ids=["weighted cloud", "equal weights"])
def test_weights_of_a_measurement_no_particle_is_near_are_the_normalised_likelihoods(resampled_before: bool) -> None:
    """A measurement 60 sigma beyond every particle: every log-likelihood is below -1000, so the
    exponential of each underflows; the weights must still be the normalised likelihoods
    (scipy's softmax of the log-weights, the oracle) and the step a correction, not a reset."""
    from scipy.special import log_softmax, softmax

    m = uncorrelated_model(1)
    # an ordinary correction first: its unequal weights are kept, or resampled to equal ones
    pf = ParticleFilter(m, particles=400, seed=3, proposal="bootstrap",
                        resample_threshold=1.0 if resampled_before else 0.0)
    u = np.array([0.3])
    pf.predict(u)
    pf.correct(m.C @ pf.x + 0.2, u)
    pf.predict(u)
    pf.resample_threshold = 0.0   # the weights of the next correction stay readable
    logw0 = pf.log_weights.copy()
    assert (np.ptp(logw0) == 0.0) == resampled_before
    X = pf.states.copy()                        # (Np, n): the bootstrap cloud's points
    R = float(pf.system.R[0, 0])
    Yp = X @ m.C[0] + float(m.D[0] @ u)
    y = np.array([Yp.max() + 60.0 * np.sqrt(R)])
    loglik = -0.5 * (y[0] - Yp) ** 2 / R
    assert loglik.max() < -1000.0   # exp underflows below -745
    r = pf.correct(y, u)
    assert r.corrected and pf.health.resets == 0 and np.all(np.isfinite(r.x))
    expect = softmax(logw0 + loglik)
    np.testing.assert_allclose(pf.weights, expect, rtol=1e-9, atol=1e-300)
    np.testing.assert_allclose(pf.log_weights, log_softmax(logw0 + loglik), rtol=1e-9, atol=1e-9)
    assert abs(pf.weights.sum() - 1.0) < 1e-12


def test_reproducible_with_a_seed() -> None:
    m = correlated_model()
    u, y, _ = simulate_model(m, 100, seed=4)
    a = run(ParticleFilter(m, particles=300, seed=7), u, y)
    b = run(ParticleFilter(m, particles=300, seed=7), u, y)
    c = run(ParticleFilter(m, particles=300, seed=8), u, y)
    np.testing.assert_array_equal(a.x, b.x)
    assert np.abs(a.x - c.x).max() > 0
    # reset re-seeds: the same run again
    pf = ParticleFilter(m, particles=300, seed=7)
    run(pf, u, y)
    pf.reset()
    np.testing.assert_array_equal(run(pf, u, y).x, a.x)


def test_systematic_resampling_counts() -> None:
    """Systematic resampling gives particle i either floor(N w_i) or ceil(N w_i) copies."""
    rng = np.random.default_rng(3)
    w = rng.random(1000) ** 4
    w /= w.sum()
    for _ in range(20):
        idx = systematic_resample(w, rng)
        counts = np.bincount(idx, minlength=w.size)
        assert counts.sum() == w.size
        assert np.all(counts >= np.floor(w.size * w) - 1e-9) and np.all(counts <= np.ceil(w.size * w) + 1e-9)


@pytest.mark.parametrize("threshold,expect", [(0.0, "never"), (1.0, "always")])
def test_resample_threshold(threshold: float, expect: str) -> None:
    m = correlated_model()
    u, y, _ = simulate_model(m, 50, seed=4)
    pf = ParticleFilter(m, particles=200, seed=0, resample_threshold=threshold)
    run(pf, u, y)
    assert pf.resamples == (0 if expect == "never" else 50)
    if expect == "never":
        assert pf.ess < 200
        np.testing.assert_allclose(np.exp(pf.log_weights), pf.weights, rtol=1e-12)


def test_step_time_with_1000_particles_on_the_7_state_model() -> None:
    """Regression bound only (shared CI cores): the goal is < 100 us per step, see the report."""
    m = seed_model("seed000_linsys2")
    u, y, _ = simulate_model(m, 400, seed=2, u_std=20.0)
    pf = ParticleFilter(m, particles=1000, seed=0, P0=1e-6 * np.eye(7))
    t0 = time.perf_counter()
    for k in range(400):
        pf.step(u[k], y[k])
    per_step = (time.perf_counter() - t0) / 400
    assert per_step < 2e-3, f"{per_step * 1e6:.0f} us per step"


def test_regularisation_keeps_the_cloud_diverse_on_the_innovations_model() -> None:
    """Innovations form (Q - N R^-1 N' = 0: no process noise after a correction): without the
    regularisation kernel resampled duplicates stay identical; with it (default c = 1) every particle
    is distinct, and the 1-step predictions still equal the KF's (the kernel keeps the cloud's mean
    and covariance). Measured: 346 vs 1000 distinct particles of 1000 after 600 steps."""
    m = seed_model("seed000_linsys2")
    u, y, _ = simulate_model(m, 600, seed=2, u_std=20.0)
    P0 = 1e-6 * np.eye(7)
    kf = run(KalmanFilter(m, P0=P0, freeze_tol=0.0), u, y)
    distinct = {}
    for c in (0.0, 1.0):
        pf = ParticleFilter(m, particles=1000, seed=1, P0=P0, regularisation=c)
        tr = run(pf, u, y)
        assert pf.resamples >= 1
        distinct[c] = len(np.unique(pf.states, axis=0))
        err = tr.y_pred[300:] - kf.y_pred[300:]
        assert np.sqrt(np.mean(err ** 2)) < 0.05 * np.sqrt(m.noise_variance[0, 0])
    assert distinct[0.0] < 0.5 * 1000 and distinct[1.0] == 1000, distinct
    with pytest.raises(ValueError, match="option 'regularisation'"):
        ParticleFilter(m, particles=100, regularisation=5.0)


@pytest.mark.parametrize("proposal", ["optimal", "bootstrap"])
def test_first_correction_from_a_point_prior_is_the_kalman_update(proposal: str) -> None:
    """P0 = 0: every particle starts at x0, so after one prediction the prior is the single Gaussian
    N(A x0 + B u + G N R^-1 v0, G (Q - N R^-1 N') G') (correlated noise). The optimal proposal
    corrects it exactly: y_pred, S, NIS, x(1|1) and P(1|1) equal the Kalman filter's to round-off;
    the bootstrap proposal only to Monte-Carlo error (its weights depend on the drawn noise)."""
    m = correlated_model()
    u, y, _ = simulate_model(m, 2, seed=5)
    P0 = np.zeros((3, 3))
    kf = KalmanFilter(m, P0=P0, freeze_tol=0.0)
    pf = ParticleFilter(m, particles=2000, seed=0, P0=P0, proposal=proposal)
    for k in range(2):
        a, b = kf.step(u[k], y[k]), pf.step(u[k], y[k])
    if proposal == "optimal":
        for name in ("y_pred", "S", "x", "P"):
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-10, atol=1e-12, err_msg=name)
        assert b.nis == pytest.approx(a.nis, rel=1e-10)
    else:
        assert np.abs(b.x - a.x).max() > 1e-6   # not exact ...
        z = (b.x - a.x) / np.sqrt(np.diag(a.P))
        assert np.abs(z).max() < 0.2            # ... but within ~5 Monte-Carlo errors sqrt(1 / ESS)


@pytest.mark.parametrize("noise", list(NOISE_MODELS))
@pytest.mark.parametrize("proposal,user", [("optimal", "f"), ("bootstrap", "f"), ("bootstrap", "fh")])
def test_user_functions_equal_to_the_model_give_the_same_numbers(proposal: str, user: str, noise: str) -> None:
    """The general path (vectorised user ``f``, and ``h`` with the bootstrap proposal) on the model's
    own linear maps: the same random draws, so the same estimates up to floating-point summation
    order. The bootstrap case also with one correction in 3 (the optimal proposal propagates the
    mixture exactly between corrections only with the model's linear f: with a user f it draws).
    With independent noise and the model's f, the optimal proposal's draw is propagated in the
    prediction's product (see correct): the user f draws, then propagates, as two steps."""
    m = NOISE_MODELS[noise]()
    u, y, _ = simulate_model(m, 60, seed=8)
    if proposal == "bootstrap":
        y[1::3] = np.nan
        y[2::3] = np.nan
    f = lambda X, v: X @ m.A.T + v @ m.B.T          # noqa: E731  (Np, n), (m,) -> (Np, n)
    h = lambda X, v: X @ m.C.T + v @ m.D.T          # noqa: E731
    fns = {"f": f} if user == "f" else {"f": f, "h": h}
    a = run(ParticleFilter(m, particles=300, seed=2, proposal=proposal), u, y)
    b = run(ParticleFilter(m, particles=300, seed=2, proposal=proposal, **fns), u, y)
    np.testing.assert_allclose(b.x, a.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b.y_pred, a.y_pred, rtol=1e-9, atol=1e-12)


def test_optimal_proposal_needs_the_linear_measurement() -> None:
    m = correlated_model()
    with pytest.raises(ValueError, match="option 'proposal'"):
        ParticleFilter(m, particles=10, proposal="optimal", h=lambda X, v: X @ m.C.T)
    with pytest.raises(ValueError, match="option 'proposal'"):
        ParticleFilter(m, particles=10, proposal="auxiliary")
    assert ParticleFilter(m, particles=10, h=lambda X, v: X @ m.C.T).proposal == "bootstrap"


@pytest.mark.parametrize("noise", list(NOISE_MODELS))
def test_forecast_of_the_linear_model_equals_the_propagated_particles(noise: str) -> None:
    """With the model's linear maps the forecast propagates the weighted mean only; the same filter
    given the same maps as a user ``f`` (same random draws) propagates every particle. Checked after
    each correction (the step's time update pending) and after each prediction."""
    m = NOISE_MODELS[noise]()
    u, y, _ = simulate_model(m, 40, seed=5)
    f = lambda X, v: X @ m.A.T + v @ m.B.T          # noqa: E731
    a = ParticleFilter(m, particles=200, seed=4)
    b = ParticleFilter(m, particles=200, seed=4, f=f)
    U = np.linspace(-1.0, 1.0, 6 * m.m).reshape(6, m.m)
    for k in range(len(u)):
        for est in (a, b):
            est.correct(y[k], u[k])
        np.testing.assert_allclose(a.forecast(U, 6), b.forecast(U, 6), rtol=1e-9, atol=1e-12)
        for est in (a, b):
            est.predict(u[k])
        np.testing.assert_allclose(a.forecast(u[k], 3), b.forecast(u[k], 3), rtol=1e-9, atol=1e-12)
    assert a.forecast(u[0], 0).shape == (0, m.p)


@pytest.mark.parametrize("noise", list(NOISE_MODELS))
@pytest.mark.parametrize("proposal", ["optimal", "bootstrap"])
def test_covariance_read_late_equals_covariance_read_at_once(proposal: str, noise: str) -> None:
    """The step's P is computed when first read: reading every step's P after the whole run (or on a
    copy of the result) gives what reading it at once gives, and it is the weighted covariance of the
    cloud (numpy's, with the mixture's component covariance for the optimal proposal)."""
    import copy
    import pickle

    m = NOISE_MODELS[noise]()
    u, y, _ = simulate_model(m, 80, seed=6)
    a = ParticleFilter(m, particles=300, seed=1, proposal=proposal)
    b = ParticleFilter(m, particles=300, seed=1, proposal=proposal)
    at_once, late = [], []
    for k in range(len(u)):
        ra = a.correct(y[k], u[k])
        at_once.append(ra.P.copy())
        if proposal == "bootstrap" and a.weights is not a._uniform[0]:   # not resampled: the cloud is the estimate's
            np.testing.assert_allclose(ra.P, np.cov(a.states.T, aweights=a.weights, bias=True), rtol=1e-9,
                                       atol=1e-14)
        a.predict(u[k])
        late.append(b.correct(y[k], u[k]))
        b.predict(u[k])
    assert a.resamples > 5
    for k, r in enumerate(late):
        if k % 3 == 0:
            r = pickle.loads(pickle.dumps(r))
        elif k % 3 == 1:
            r = copy.deepcopy(r)
        np.testing.assert_array_equal(r.P, at_once[k])


@pytest.mark.parametrize("order", ["means first", "P first"])
def test_cloud_moments_of_shifted_means_equal_numpy_weighted_moments(order: str) -> None:
    """The moments of the mixture sum_i w_i N(X_i + L V_i, extra), formed lazily from (X, L, V),
    equal numpy's weighted mean and covariance of the explicit means plus extra, whichever of
    ``means`` and ``P`` is read first; the inputs are left as they were."""
    rng = np.random.default_rng(3)
    n, q, Np = 4, 2, 500
    X, L, V = rng.standard_normal((n, Np)), rng.standard_normal((n, q)), rng.standard_normal((q, Np))
    w = rng.random(Np)
    w /= w.sum()
    extra = np.diag([0.1, 0.2, 0.3, 0.4])
    kept = (X.copy(), L.copy(), V.copy())
    mom = CloudMoments(X, w, extra, (L, V))
    M = X + L @ V
    np.testing.assert_allclose(mom.x, np.average(M, axis=1, weights=w), rtol=1e-12, atol=1e-14)
    first, second = ("means", "P") if order == "means first" else ("P", "means")
    got = {first: getattr(mom, first)}
    got[second] = getattr(mom, second)
    np.testing.assert_allclose(got["means"], M, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(got["P"], np.cov(M, aweights=w, bias=True) + extra, rtol=1e-10, atol=1e-14)
    for before, after in zip(kept, (X, L, V)):
        np.testing.assert_array_equal(before, after)
