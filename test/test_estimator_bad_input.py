"""Bad data never crashes an estimator (skipped, held, counted); bad options raise named ValueErrors."""
from __future__ import annotations

import numpy as np
import pytest
from estimator_cases import correlated_model, seed_model, simulate_model
from filterpy.kalman import KalmanFilter as FilterPyKF

from kf_estimator.estimators import ESTIMATORS, KalmanFilter, build_estimator, register_estimator, run
from kf_estimator.estimators.base import Estimator

KINDS = ["kalman", "ekf", "ukf", "pf"]


def _opts(kind: str) -> dict:
    return {"particles": 300, "seed": 0} if kind == "pf" else {}


def test_nan_entry_is_a_partial_update_with_the_measured_rows() -> None:
    """UAV (2 outputs): a NaN in one output corrects with the other row only (filterpy with that H, R)."""
    m = seed_model("seed001_uav_lateral")
    u, y, _ = simulate_model(m, 60, seed=3, u_std=0.5)
    y = y.copy()
    y[5::7, 1] = np.nan
    y[9::11, 0] = np.inf
    kf = KalmanFilter(m, P0=m.Q + 1e-6 * np.eye(4), freeze_tol=0.0)
    fp = FilterPyKF(dim_x=4, dim_z=2, dim_u=1)
    fp.F, fp.B, fp.Q = m.A.copy(), m.B.copy(), m.Q.copy()
    fp.x, fp.P = np.zeros(4), m.Q + 1e-6 * np.eye(4)
    for k in range(60):
        r = kf.step(u[k], y[k])
        ok = np.isfinite(y[k])
        fp.update(y[k][ok], R=m.R[np.ix_(ok, ok)], H=m.C[ok])
        assert r.n_measured == ok.sum()
        assert np.isnan(r.innovation[~ok]).all()
        np.testing.assert_allclose(r.x, fp.x, rtol=1e-8, atol=1e-11 * max(1.0, np.abs(fp.x).max()))
        np.testing.assert_allclose(r.P, fp.P, rtol=1e-7, atol=1e-12 * np.abs(fp.P).max())
        fp.predict(u=u[k])
    assert kf.health.nonfinite_measurements == int((~np.isfinite(y)).sum())


@pytest.mark.parametrize("kind", KINDS)
def test_all_nan_measurement_skips_the_correction(kind: str) -> None:
    m = correlated_model()
    est = build_estimator(kind, m, **_opts(kind))
    r = est.step(np.array([0.1]), np.array([np.nan, np.inf]))
    assert not r.corrected and r.n_measured == 0 and np.isnan(r.nis) and np.isnan(r.innovation).all()
    np.testing.assert_allclose(r.y_corr, r.y_pred)
    assert est.health.nonfinite_measurements == 2


@pytest.mark.parametrize("kind", KINDS)
def test_nan_input_holds_the_last_input(kind: str) -> None:
    m = correlated_model()
    u, y, _ = simulate_model(m, 40, seed=2)
    bad = u.copy()
    bad[10:13] = np.nan
    held = u.copy()
    held[10:13] = u[9]
    a_est = build_estimator(kind, m, **_opts(kind))
    a = run(a_est, bad, y)
    b = run(build_estimator(kind, m, **_opts(kind)), held, y)
    np.testing.assert_allclose(a.x, b.x, rtol=1e-12, atol=1e-12)
    assert a_est.health.nonfinite_inputs == 3


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("kind", KINDS)
def test_garbage_data_never_raises(kind: str) -> None:
    """Random mixtures of NaN, +-Inf, huge and normal values: no exception, state stays finite."""
    m = correlated_model()
    rng = np.random.default_rng(5)
    est = build_estimator(kind, m, **_opts(kind))
    choices = np.array([np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0, 1.0])
    for k in range(200):
        u = rng.choice(choices, size=1) if rng.random() < 0.3 else rng.standard_normal(1)
        y = rng.choice(choices, size=2) if rng.random() < 0.3 else rng.standard_normal(2)
        r = est.step(u, None if rng.random() < 0.1 else y)
        assert np.all(np.isfinite(est.x))
        assert r.x.shape == (3,) and r.P.shape == (3, 3)
    h = est.health
    assert h.nonfinite_measurements > 0 and h.nonfinite_inputs > 0


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("kind", KINDS)
def test_divergence_guard_resets(kind: str) -> None:
    """A state that overflows resets the filter (counted) and it goes on; absurd but finite
    measurements do not crash it either."""
    m = correlated_model()
    est = build_estimator(kind, m, **_opts(kind))
    u, y, _ = simulate_model(m, 30, seed=1)
    for k in range(5):
        est.step(u[k], y[k])
    est.step(u[5], np.array([1e308, -1e308]))
    est.step(u[6], np.array([1e308, 1e308]))
    assert np.all(np.isfinite(est.x))
    resets = est.health.resets
    est.reset(x0=np.full(3, 1e308))
    est.step(u[7], y[7])
    est.step(u[8], y[8])
    assert est.health.resets > resets
    assert np.all(np.isfinite(est.x)) and np.all(np.isfinite(est.P))
    for k in range(9, 30):
        r = est.step(u[k], y[k])
    assert np.isfinite(r.nis) and r.corrected


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("key,value,match", [
    ("Q", [[1.0, 2.0], [2.0, 1.0]], r"'Q'.*positive semi-definite"),
    ("Q", [[1.0, 0.0], [0.5, 1.0]], r"'Q'.*symmetric"),
    ("R", [1.0, 2.0, 3.0], r"'R'.*2 x 2"),
    ("R", [[1.0, np.nan], [np.nan, 1.0]], r"'R'.*finite"),
    ("P0", -np.eye(3), r"'P0'.*positive semi-definite"),
    ("x0", [1.0, 2.0], r"'x0'.*3 numbers"),
    ("N", [[5.0, 0.0], [0.0, 5.0]], r"'N'.*positive semi-definite"),
])
def test_bad_overrides_are_named(kind: str, key: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        build_estimator(kind, correlated_model(), **{key: value}, **_opts(kind))


def test_overrides_are_applied() -> None:
    m = correlated_model()
    kf = build_estimator("kalman", m, Q=[0.1, 0.2], R=np.diag([0.3, 0.4]), x0=[1, 2, 3], P0=[1, 1, 1])
    np.testing.assert_allclose(kf.system.Q, np.diag([0.1, 0.2]))
    np.testing.assert_allclose(kf.system.R, np.diag([0.3, 0.4]))
    assert not kf.system.N.any()   # a changed Q/R drops the identified correlation
    np.testing.assert_allclose(kf.x, [1, 2, 3])
    # an (n, n) Q means G = I
    kf = build_estimator("kalman", m, Q=np.eye(3))
    np.testing.assert_allclose(kf.system.G, np.eye(3))


def test_factory_names_unknown_options_and_kinds() -> None:
    m = correlated_model()
    with pytest.raises(ValueError, match=r"unknown option \['particles'\].*allowed.*steady_state"):
        build_estimator("kalman", m, particles=10)
    with pytest.raises(ValueError, match=r"'kalmann'.*allowed.*'ekf'"):
        build_estimator("kalmann", m)
    with pytest.raises(ValueError, match="particles"):
        build_estimator("pf", m, particles=1)
    with pytest.raises(ValueError, match="alpha"):
        build_estimator("ukf", m, alpha=0.0)
    with pytest.raises(ValueError, match="resample_threshold"):
        build_estimator("pf", m, resample_threshold=2.0)
    with pytest.raises(ValueError, match="use_model_gain"):
        build_estimator("kalman", m, use_model_gain=True)


def test_registration_is_open() -> None:
    calls = []

    def build(model, prediction_period=None, **options) -> Estimator:
        calls.append(options)
        return KalmanFilter(model, prediction_period)

    register_estimator("test_kind", build, ("order",))
    try:
        est = build_estimator("test_kind", correlated_model(), order=2)
        assert isinstance(est, KalmanFilter) and calls == [{"order": 2}]
        with pytest.raises(ValueError, match="already registered"):
            register_estimator("test_kind", build, ())
    finally:
        del ESTIMATORS["test_kind"]


def test_pf_needs_a_positive_definite_R() -> None:
    with pytest.raises(ValueError, match="'R'.*positive definite"):
        build_estimator("pf", correlated_model(), R=np.diag([1.0, 0.0]))


def test_wrong_measurement_length_is_named() -> None:
    kf = build_estimator("kalman", correlated_model())
    with pytest.raises(ValueError):
        kf.step(np.zeros(1), np.zeros(3))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("options", [{"steady_state": True}, {"use_model_gain": True},
                                     {"use_model_gain": True, "steady_state": True}, {}])
def test_kalman_modes_on_garbage_data(options: dict) -> None:
    """Every Kalman mode (fast paths included) on the innovations model with NaN/Inf/huge data."""
    m = seed_model("seed000_linsys2")
    rng = np.random.default_rng(9)
    kf = build_estimator("kalman", m, **options)
    choices = np.array([np.nan, np.inf, -np.inf, 1e300, 0.0, 1.0])
    for k in range(300):
        u = rng.choice(choices, size=1) if rng.random() < 0.2 else rng.standard_normal(1)
        y = rng.choice(choices, size=1) if rng.random() < 0.2 else rng.standard_normal(1)
        r = kf.step(u, y)
        assert np.all(np.isfinite(kf.x)) and r.x.shape == (7,)
        if not np.isfinite(y).all():
            assert not r.corrected
    assert kf.health.nonfinite_measurements > 0
