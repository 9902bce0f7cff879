"""Grey-box identification: structures of seeds 000 / 001, bounded PEM, covariance calibration, sweep."""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
from _identification_sims import arm_record, arm_truth, uav_records, uav_truth
from scipy.linalg import solve_continuous_are, solve_discrete_are
from scipy.signal import lfilter

from kf_estimator.data.dataset import IOData
from kf_estimator.identification.errors import IdentificationError
from kf_estimator.identification.greybox import GreyStructure, greyest, kalman_innovations
from kf_estimator.identification.metrics import fit_energy_percent, fit_percent
from kf_estimator.identification.order_sweep import order_sweep
from kf_estimator.identification.simulate import simulate
from kf_estimator.identification.structures import get_structure, robot_arm_flexible, uav_lateral
from kf_estimator.identification.uncertainty import frequency_response
from kf_estimator.model.statespace import Parameter

# ----------------------------------------------------------------------------- seed 001


def test_uav_structure_reproduces_the_seed_printed_matrices():
    st = uav_lateral.structure(initial=list(uav_lateral.SEED_RHO))
    m = st.model(st.values())
    A = [[3.8599, -2.7947, 1.7995, -0.8695], [2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0.5, 0]]
    C = [[0, 0, 0, 1.065e-5], [0, -0.0559, 0.1115, -0.1112]]
    np.testing.assert_allclose(m.A, A, atol=6e-5)
    np.testing.assert_allclose(m.B.ravel(), [0.125, 0, 0, 0], atol=0)
    np.testing.assert_allclose(m.C, C, rtol=1e-3, atol=1e-7)
    assert m.Ts == 0.01 and np.all(m.K == 0)


def test_uav_transfer_functions_are_the_rho_polynomials_with_unit_dc_gain():
    rho, m = uav_truth()
    assert 1 + rho[:4].sum() == pytest.approx(rho[4], rel=1e-12)
    assert abs(rho[3] - uav_lateral.SEED_RHO[3]) < uav_lateral.SEED_STD[3]
    w = np.logspace(-2, np.log10(0.99 * np.pi / 0.01), 50)
    z = np.exp(1j * w * 0.01)
    D = np.polyval(np.r_[1, rho[:4]], z)
    G = frequency_response(m, w)
    np.testing.assert_allclose(G[0, 0], rho[4] / D, rtol=1e-9)
    np.testing.assert_allclose(G[1, 0], np.polyval(rho[5:], z) / D, rtol=1e-9)
    assert abs(frequency_response(m, [1e-6])[0, 0, 0]) == pytest.approx(1.0, rel=1e-4)


def _uav_fit(noise_seed: int):
    recs = uav_records(noise_seed)
    st = uav_lateral.structure(data=recs[:2])
    return recs, greyest(recs[:2], st)


def test_uav_lateral_recovers_rho_and_validates_on_third_prbs():
    rho, _ = uav_truth()
    recs, res = _uav_fit(11)
    z = (res.theta - rho) / res.std
    assert res.theta_names == uav_lateral.NAMES
    assert np.all(np.abs(z) < 4), z
    assert res.criteria["s2"] == pytest.approx(1.0, abs=0.05)   # V^-1/2 weighting is right
    val = recs[2]
    fit = fit_energy_percent(val.y, simulate(res.model, val.u))
    assert np.all(fit > [99.9, 99.0]), fit
    np.testing.assert_allclose(np.diag(res.model.noise_variance), np.diag(uav_lateral.V), rtol=0.05)


def test_uav_lateral_covariance_calibration_20_noise_seeds():
    """Over 20 noise seeds >= 90 % of the 160 estimates lie within 3 reported std of the truth."""
    rho, _ = uav_truth()
    start = time.perf_counter()
    z = []
    for seed in range(20):
        _, res = _uav_fit(1000 + seed)
        z.append((res.theta - rho) / res.std)
    elapsed = time.perf_counter() - start
    z = np.abs(np.array(z))
    frac3 = float(np.mean(z <= 3))
    rms = float(np.mean(np.sqrt(np.mean(z ** 2, axis=0))))
    print(f"uav_lateral: {frac3:.3f} within 3 std, rms z {rms:.2f}; 20 fits in {elapsed:.1f} s")
    assert frac3 >= 0.90
    # the std is not simply inflated either: rms of (estimate - truth) / std near 1
    # (chi2 with 20 dof: outside [0.6, 1.5] with probability < 0.5 %)
    assert 0.6 <= rms <= 1.5


def test_uav_unweighted_fit_is_worse_than_v_weighted():
    """Weighting matters: with identity weighting the rho std grow (position drowned by accel noise)."""
    recs = uav_records(5, n_records=2)
    st = uav_lateral.structure(data=recs)
    weighted = greyest(recs, st)
    plain = greyest(recs, st, weighting=np.eye(2))
    assert np.all(plain.std[:4] > 5 * weighted.std[:4])


def test_order_sweep_marks_improper_cells_and_finds_the_true_orders():
    recs = uav_records(3, n_records=1, N=6000)
    rows = order_sweep(recs, den_orders=(2, 4), num_orders=((0, 0), (0, 2), (0, 3)),
                       output_covariance=uav_lateral.V)
    cell = {(r["den_order"], tuple(r["num_orders"])): r for r in rows}
    assert cell[(2, (0, 3))]["status"] == "n/a"
    best = cell[(4, (0, 2))]
    assert best["status"] == "ok" and np.all(np.array(best["fit_energy_percent"]) > [99.9, 99.0])
    assert cell[(2, (0, 0))]["fit_energy_percent"][1] < best["fit_energy_percent"][1] - 20
    assert len(rows) == 6


# ----------------------------------------------------------------------------- seed 000


def test_robot_arm_initial_guess_and_kalman_gain_match_the_seed():
    st = robot_arm_flexible.structure()
    v = dict(zip(st.names, st.values()))
    printed_ini = {"k31": 3493, "k33": 12.26, "k34": 10.59, "b": 169.6, "k41": 1022, "k42": 1004,
                   "k43": 3.098, "k44": 3.588, "k45": 0.4902, "k52": 2943, "k5": 1.437}
    for k, val in printed_ini.items():
        assert v[k] == pytest.approx(val, rel=1e-3), k
    assert np.all(st.model(st.values()).K == 0)      # r = 0 -> K = 0
    # the seed's estimate sysGR and its printed K (MATLAB kalman(ss(A,eye(5),C,0,0),Rw,Ry))
    gr = [2102, 7.171, 9.767, 120.7, 721.2, 411.5, 0.05869, 2.068, 0.0008415, 3886, 17.25,
          3.96, 0.1688, 5.82, 290.8, 8755]
    K = st.model(np.array(gr, dtype=float)).K.ravel()
    np.testing.assert_allclose(K, [-1.263, -0.1483, 65.71, -2.804, 4.162], rtol=2e-3)


def test_kalman_design_matches_independent_riccati():
    A = np.array([[0.9, 0.2], [0.0, 0.7]])
    C = np.array([[1.0, 0.5]])
    Rw, Ry = np.diag([0.3, 0.1]), np.array([[0.2]])
    K, S = kalman_innovations(A, C, Rw, Ry, "discrete")
    Pd = solve_discrete_are(A.T, C.T, Rw, Ry)
    S_ref = C @ Pd @ C.T + Ry
    K_ref = A @ Pd @ C.T @ np.linalg.inv(S_ref)
    np.testing.assert_allclose(K, K_ref, rtol=1e-10)
    np.testing.assert_allclose(S, S_ref, rtol=1e-10)
    # continuous: K = P C' Ry^-1 with P solving A P + P A' - P C' Ry^-1 C P + Rw = 0
    Ac = np.array([[-1.0, 2.0], [0.0, -3.0]])
    Kc, _ = kalman_innovations(Ac, C, Rw, Ry, "continuous")
    P = solve_continuous_are(Ac.T, C.T, Rw, Ry)
    np.testing.assert_allclose(Kc, P @ C.T / Ry[0, 0], rtol=1e-10)
    assert np.all(kalman_innovations(Ac, C, 0 * Rw, Ry, "continuous")[0] == 0)


def test_robot_arm_recovers_known_parameters_within_bounds():
    """Data from the 5-state structure itself (3000 samples at Ts = 0.005, innovations std 1.4
    rad/s on a ~21 rad/s signal), fitted from the seed's physical initial guess. Tolerances:
    every estimate >= 0 (bounds); every significant parameter (std <= 20 %) within 3 reported
    std of the truth; the poles within 3 %; noise-free simulation on a fresh input fits the true
    model's output by >= 98 % (the initial guess: ~78 %). Only 4-6 of the 16 parameters are
    significant: a single speed output does not determine all the k's (their std says so)."""
    data = arm_record()
    truth = arm_truth()
    st = robot_arm_flexible.structure()
    res = greyest(data, st)
    est = res.theta
    assert np.all(est >= 0)
    sig = 100 * res.std / np.abs(est) <= 20
    assert sig.sum() >= 4
    assert np.all(np.abs(est - truth)[sig] <= 3 * res.std[sig])
    true_model = st.model(truth)
    p_true = np.sort_complex(np.linalg.eigvals(true_model.A))
    p_est = np.sort_complex(np.linalg.eigvals(res.model.A))
    assert np.all(np.abs(p_est - p_true) / np.abs(p_true) < 0.03), (p_est, p_true)
    fresh = arm_record(seed=5)
    y_true = simulate(true_model, fresh.u, Ts=fresh.Ts)
    assert fit_percent(y_true, simulate(res.model, fresh.u, Ts=fresh.Ts))[0] >= 98.0
    assert fit_percent(y_true, simulate(st.model(st.values()), fresh.u, Ts=fresh.Ts))[0] < 90.0
    assert res.model.domain == "continuous" and res.model.K.shape == (5, 1)


# ----------------------------------------------------------------------------- generic


def _first_order(amax: float) -> GreyStructure:
    return GreyStructure(
        name="first_order", domain="discrete", Ts=1.0,
        parameters=[Parameter("a", 0.5, min=0.0, max=amax), Parameter("b", 1.0), Parameter("c", 1.0, fixed=True)],
        matrices=lambda p: ([[p["a"]]], [[p["b"]]], [[p["c"]]], [[0.0]], [[0.0]]),
    )


def test_bounds_are_respected_and_fixed_parameters_stay():
    rng = np.random.default_rng(4)
    u = rng.standard_normal(2000)
    y = lfilter([0, 2.0], [1, -0.9], u) + 0.01 * rng.standard_normal(2000)
    data = IOData(u=u, y=y, Ts=1.0)
    free = greyest(data, _first_order(1.0))
    assert free.theta == pytest.approx([0.9, 2.0], abs=2e-3)
    capped = greyest(data, _first_order(0.8))
    assert capped.theta[0] == pytest.approx(0.8, abs=1e-9)
    assert "a" in capped.criteria["at_bounds"]
    assert capped.theta_names == ["a", "b"] and capped.model.C[0, 0] == 1.0


def test_structures_resolve_by_name_and_module_function():
    a = get_structure("uav_lateral")
    b = get_structure("kf_estimator.identification.structures.uav_lateral:structure")
    assert a.names == b.names == uav_lateral.NAMES
    with pytest.raises(IdentificationError, match="not a registered name"):
        get_structure("no_such_structure")
    with pytest.raises(IdentificationError, match="has no function"):
        get_structure("kf_estimator.identification.structures.uav_lateral:nope")
    data = IOData(u=np.zeros(10), y=np.zeros((10, 3)), Ts=0.01)
    with pytest.raises(IdentificationError, match="1 inputs / 2 outputs"):
        greyest(data, "uav_lateral")


def test_greyest_by_name_gets_the_data_based_start():
    recs = uav_records(8, n_records=2, N=5000)
    by_name = greyest(recs, "uav_lateral")
    explicit = greyest(recs, uav_lateral.structure(data=recs))
    np.testing.assert_allclose(by_name.theta, explicit.theta, rtol=1e-10)
    rho, _ = uav_truth()
    assert np.all(np.abs(by_name.theta - rho) < 4 * by_name.std)


def test_estimated_weighting_converges_to_the_noise_covariance():
    """No weighting given (generic shared_tf structure): the refit weighted by the residual
    covariance lands on the V-weighted estimate, and that covariance is V."""
    recs = uav_records(9, n_records=2, N=6000)
    auto = greyest(recs, get_structure("shared_tf", den_order=4, num_orders=(0, 2), Ts=0.01, data=recs))
    known = greyest(recs, uav_lateral.structure(data=recs))
    Lam = np.array(auto.criteria["weighting"])
    np.testing.assert_allclose(np.diag(Lam), np.diag(uav_lateral.V), rtol=0.05)
    assert abs(Lam[0, 1]) / np.sqrt(Lam[0, 0] * Lam[1, 1]) < 0.05
    assert np.all(np.abs(auto.theta - known.theta) < 0.2 * known.std)


def test_order_sweep_flags_a_finite_but_divergent_simulation(monkeypatch):
    """An unstable cell whose short simulation stays finite (FIT -1e7 %) is a failure, not "ok"."""
    import kf_estimator.identification.order_sweep as sweep
    data = IOData(u=np.ones((200, 1)), y=np.ones((200, 1)), Ts=1.0)
    real = sweep.greyest

    def unstable(recs, st, **kw):
        res = real(recs, st, **kw)
        res.model = res.model.with_changes(A=np.array([[1.05]]))   # |pole| > 1: y grows to 1e4
        return res

    monkeypatch.setattr(sweep, "greyest", unstable)
    rows = order_sweep(data, den_orders=[1], num_orders=[[0]])
    assert rows[0]["status"].startswith("failed") and "unstable" in rows[0]["status"]


def test_structures_do_not_import_the_estimator():
    """The structure registry and GreyStructure stand without greybox (no import cycle)."""
    code = ("import sys\nimport kf_estimator.identification.structures as s\n"
            "s.get_structure('uav_lateral')\n"
            "print('kf_estimator.identification.greybox' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr
