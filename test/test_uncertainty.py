"""Parameter table, Monte-Carlo models from N(theta, Sigma), pole/zero clouds and Bode bands."""
from __future__ import annotations

import numpy as np
import pytest
from _identification_sims import uav_records, uav_truth

from kf_estimator.identification.errors import IdentificationError
from kf_estimator.identification.greybox import greyest
from kf_estimator.identification.result import IdentResult
from kf_estimator.identification.structures import uav_lateral
from kf_estimator.identification.uncertainty import (
    bode_band,
    draw_parameters,
    frequency_grid,
    frequency_response,
    monte_carlo,
    parameter_table,
    pole_zero_cloud,
)


def _seed_result(scale: float = 1.0) -> IdentResult:
    """The seed-001 estimate with the printed std and a known correlation among rho1..rho4."""
    rho, model = uav_truth()
    std = uav_lateral.SEED_STD * scale
    corr = np.eye(8)
    corr[:4, :4] = 0.6 + 0.4 * np.eye(4)
    cov = corr * np.outer(std, std)
    st = uav_lateral.structure(initial=rho)
    return IdentResult(model=model, theta=rho, theta_names=list(uav_lateral.NAMES), covariance=cov,
                       rebuild=lambda th: st.model(th))


@pytest.fixture(scope="module")
def fitted() -> IdentResult:
    """uav_lateral fitted to two simulated PRBS records: a real, strongly correlated covariance."""
    recs = uav_records(21, n_records=2)
    return greyest(recs, uav_lateral.structure(data=recs))


def test_parameter_table_matches_the_seed_std_percent_column():
    rows = parameter_table(_seed_result())
    printed = [0.0421, 0.0855, 0.1303, 0.1764, 1.0796, 1.1481, 1.1483, 1.1485]
    assert [r["name"] for r in rows] == uav_lateral.NAMES
    for r, pct in zip(rows, printed):
        assert r["std_percent"] == pytest.approx(100 * r["std"] / abs(r["value"]), rel=1e-12)
        # the printed std are rounded to two digits: std % agrees within that rounding (4 %)
        assert r["std_percent"] == pytest.approx(pct, rel=0.04)
        assert r["significant"]
    big = _seed_result(scale=30.0)   # rho5..8 then above 20 %, rho1..4 below
    flags = [r["significant"] for r in parameter_table(big)]
    assert flags == [True] * 4 + [False] * 4


def test_monte_carlo_draws_have_the_given_covariance():
    res = _seed_result()
    models = monte_carlo(res, n=500, seed=7)
    assert len(models) == 500
    th = np.array([m.extra["theta"] for m in models])
    np.testing.assert_allclose(th, draw_parameters(res, 500, seed=7))   # reproducible
    S = np.cov(th, rowvar=False)
    sd = np.sqrt(np.diag(S))
    np.testing.assert_allclose(sd, np.sqrt(np.diag(res.covariance)), rtol=0.12)
    assert np.all(np.abs(th.mean(axis=0) - res.theta) < 4 * sd / np.sqrt(500))
    corr = S / np.outer(sd, sd)
    assert np.all(np.abs(corr[:4, :4][~np.eye(4, dtype=bool)] - 0.6) < 0.1)
    assert np.abs(corr[4, 5]) < 0.15
    # each model is the structure at its draw
    np.testing.assert_allclose(models[0].A[0], -th[0, :4] * np.array([8, 4, 4, 8]) / 8)


def test_pole_zero_cloud_has_shared_poles_and_acceleration_zeros_only(fitted):
    models = monte_carlo(fitted, n=100, seed=1)
    cloud = pole_zero_cloud(models)
    _, nominal = uav_truth()
    assert cloud.poles.shape == (100, 4)
    assert all(len(z) == 0 for z in cloud.zeros[(0, 0)])          # position: 0th-order numerator
    assert all(len(z) == 2 for z in cloud.zeros[(1, 0)])          # acceleration: 2nd-order numerator
    p_nom = np.sort_complex(np.linalg.eigvals(nominal.A))
    assert np.max(np.abs(np.median(cloud.poles.real, axis=0) - p_nom.real)) < 1e-3
    assert np.all(np.abs(cloud.poles) < 1)                        # every draw stable


def test_bode_band_contains_the_nominal_response(fitted):
    res = fitted
    models = monte_carlo(res, n=200, seed=3)
    w = frequency_grid(res.model, 60)
    band = bode_band(models, w, percentiles=(2.5, 50, 97.5), nominal=res.model)
    nom = frequency_response(res.model, w)
    assert band.magnitude.shape == (3, 2, 1, 60)
    lo, hi = band.magnitude[0], band.magnitude[2]
    assert np.all(lo <= np.abs(nom)) and np.all(np.abs(nom) <= hi)
    plo, phi = band.phase_deg[0], band.phase_deg[2]
    assert np.all(plo <= band.nominal_phase_deg + 1e-9) and np.all(band.nominal_phase_deg <= phi + 1e-9)
    assert np.all(hi > lo)   # a real band, not a line
    assert w[-1] < np.pi / 0.01


def test_independent_printed_std_give_unstable_draws():
    """Why the full covariance matters: rho1..rho4 drawn with the printed std but (almost)
    uncorrelated make D(1) = 1 + rho1 + .. + rho4 (1.3e-6) swing by ~1e-3, so many draws are
    unstable; the fitted covariance keeps every draw stable (test above)."""
    res = _seed_result()
    res.covariance = np.diag(np.diag(res.covariance))
    poles = pole_zero_cloud(monte_carlo(res, n=100, seed=2)).poles
    assert np.mean(np.any(np.abs(poles) >= 1, axis=1)) > 0.2


def test_errors_name_what_is_missing():
    res = _seed_result()
    with pytest.raises(IdentificationError, match="no rebuild"):
        monte_carlo(IdentResult(model=res.model, theta=res.theta, covariance=res.covariance), n=2)
    with pytest.raises(IdentificationError, match="theta and its covariance"):
        draw_parameters(IdentResult(model=res.model), n=2)


def test_bj_pole_zero_cloud_has_only_the_zeros_of_B():
    """The innovations form of a BJ model has the noise poles D in A; the u -> y channel cannot
    see them, so the pencil gives decoupling zeros on top of them: the cloud must not show them."""
    import control

    from kf_estimator.identification.polyss import Polynomials, poly_to_ss
    from kf_estimator.identification.uncertainty import cancel_pairs
    poly = Polynomials(A=[1.0], B=[0, 0.8549, -1.104, 0.4614, 0.3785, -0.5058], C=[1, 0.9427, 0.818, 0.2944],
                       D=[1, -1.404, 1.054, -0.5757], F=[1, -1.781, 1.009, 0.3544, -0.987, 0.4076], Ts=0.005, nk=1)
    model = poly_to_ss(poly, 1.0)
    raw = control.ss(model.A, model.B, model.C, model.D, model.Ts).zeros()
    assert len(raw) > 4                                           # the fake zeros are there before
    zeros = pole_zero_cloud([model]).zeros[(0, 0)][0]
    np.testing.assert_allclose(np.sort_complex(zeros), np.sort_complex(np.roots(poly.B[1:])), atol=1e-8)
    z, p = cancel_pairs(np.array([0.5, 0.9 + 1e-9, 2.0]), np.array([0.9, 0.3]))
    np.testing.assert_allclose(z, [0.5, 2.0])
    np.testing.assert_allclose(p, [0.3])
