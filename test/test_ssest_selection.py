"""ssest's candidate choice (cross-validation on the estimation record), reproducibility under load,
the determinant criterion across output scales, the offset warning and the PEM's iteration bound.

Oracles: the true system of each known-truth record (its validation simulation fit and its
frequency response), and byte equality of model files written under different machine load.
"""
from __future__ import annotations

import multiprocessing as mp
import warnings

import numpy as np
import pytest
from scipy.signal import lfilter
from ss_truth import frf, frf_error, oe_record, random_stable_system

from kf_estimator.data.dataset import IOData
from kf_estimator.data.errors import DataError
from kf_estimator.identification.candidates import (
    Candidate,
    _merge,
    choose,
    difference_se,
    format_candidates,
    sample_losses,
    variance_of_sum,
)
from kf_estimator.identification.errors import IdentificationError
from kf_estimator.identification.metrics import fit_percent
from kf_estimator.identification.pem_ss import PemOptions, pem
from kf_estimator.identification.refine import join_noise_model, noise_model, one_step, refine_noise_model
from kf_estimator.identification.simulate import estimate_initial_state, filter_states, simulate
from kf_estimator.identification.ssest import SsestOptions, offset_warnings, pem_jacobian_entries, ssest
from kf_estimator.identification.subspace import Subspace
from kf_estimator.identification.validation import Comparison
from kf_estimator.model.model_file import save_model
from kf_estimator.model.statespace import StateSpaceModel

W = np.linspace(0.0, np.pi, 256)


def _sim_fit(model: StateSpaceModel, data: IOData) -> float:
    x0 = estimate_initial_state(model, data.u, data.y)
    return float(np.mean(fit_percent(data.y, simulate(model, data.u, x0=x0))))


def _drifting_record(seed: int, N: int) -> tuple[IOData, np.ndarray, np.ndarray, np.ndarray]:
    """Order-2 plant plus a slowly drifting output disturbance (AR(1), pole 0.995): the one-step
    criterion likes a near-unit pole for it, which the simulation does not."""
    rng = np.random.default_rng(seed)
    A, B, C = random_stable_system(rng, 2, 1, 1, rmin=0.5, rmax=0.85)
    u = rng.choice([-1.0, 1.0], size=(N, 1))
    yc = filter_states(A, B, u) @ C.T
    v = lfilter([1.0], [1.0, -0.995], rng.normal(size=N))
    y = yc + (0.4 * yc.std() / v.std() * v)[:, None] + 0.05 * yc.std() * rng.normal(size=(N, 1))
    return IOData(u=u, y=y, Ts=1.0, name=f"drift{seed}"), A, B, C


def test_near_unit_disturbance_pole_does_not_win_the_simulation():
    data, A, B, C = _drifting_record(3, 3000)
    est, val = data.split(0.5)
    truth = StateSpaceModel(A=A, B=B, C=C, D=np.zeros((1, 1)), Ts=1.0, K=np.zeros((2, 1)), noise_variance=np.eye(1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = ssest(est, range(1, 8))
    fit_true, fit_new = (_sim_fit(m, val) for m in (truth, res.model))
    # not ruined: within a few points of the true plant's own simulation fit on fresh data
    assert fit_new >= fit_true - 5.0, (fit_new, fit_true, res.criteria["selection_rule"])
    # the table carries every candidate and marks the one chosen
    rows = res.criteria["candidates"]
    assert sum(r["chosen"] for r in rows) == 1 and {r["kind"] for r in rows} == {"prediction", "simulation"}
    text = format_candidates(res.criteria)
    assert "CHOSEN" in text and len(text.splitlines()) == len(rows) + 3
    assert res.model.provenance["candidate_kind"] in ("prediction", "simulation")


def _burn(stop) -> None:  # pragma: no cover - runs in a child process
    x = 0.0
    while not stop.is_set():
        x = (x + 1.0) * 0.5


def test_same_data_same_model_file_whatever_the_load(tmp_path):
    """The PEM search is bounded by iterations: a run next to CPU-burning processes writes the
    byte-identical model file."""
    rng = np.random.default_rng(21)
    A, B, C = random_stable_system(rng, 3, 2, 2)
    u, y, _ = oe_record(rng, A, B, C, 1200)
    data = IOData(u=u, y=y, Ts=0.1, name="load")
    opts = SsestOptions(orders=(2, 3, 4))
    save_model(ssest(data, options=opts).model, tmp_path / "quiet.yaml")
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    burners = [ctx.Process(target=_burn, args=(stop,), daemon=True) for _ in range(3)]
    for b in burners:
        b.start()
    try:
        save_model(ssest(data, options=opts).model, tmp_path / "loaded.yaml")
    finally:
        stop.set()
        for b in burners:
            b.join(timeout=10)
    assert (tmp_path / "quiet.yaml").read_bytes() == (tmp_path / "loaded.yaml").read_bytes()


def test_outputs_of_very_different_scales_give_the_same_model_in_user_units():
    """Two outputs in units 1e3 and 1e-3 apart: the determinant criterion is scale-invariant, so
    the model of the rescaled data is the rescaled model (frequency responses within 1 %)."""
    rng = np.random.default_rng(31)
    A, B, C = random_stable_system(rng, 3, 1, 2)
    u, y, _ = oe_record(rng, A, B, C, 2000)
    S = np.diag([1e3, 1e-3])
    opts = dict(orders=3, focus="prediction")
    M1 = ssest(IOData(u=u, y=y, Ts=1.0), **opts).model
    M2 = ssest(IOData(u=u, y=y @ S, Ts=1.0), **opts).model
    G1 = frf(M1.A, M1.B, S @ M1.C, S @ M1.D, W)
    G2 = frf(M2.A, M2.B, M2.C, M2.D, W)
    assert frf_error(G2, G1) < 0.01
    assert frf_error(G2, frf(A, B, S @ C, np.zeros((2, 1)), W)) < 0.03


def test_one_step_initial_state_is_the_same_in_any_output_units():
    """The one-step errors' least-squares x0 (the final start's criterion, the noise model's and the
    initial-state choice's) weighs each output by the inverse of its spread: outputs rescaled by
    1e3 and 1e-3 give the same x0 and the same normalised errors. Unweighted, the larger output
    alone would set x0."""
    rng = np.random.default_rng(8)
    A, B, C = random_stable_system(rng, 3, 1, 2)
    K = 0.2 * rng.normal(size=(3, 2))
    u = rng.normal(size=(400, 1))
    x = np.array([3.0, -2.0, 1.5])
    y = np.empty((400, 2))
    for t in range(400):
        y[t] = C @ x
        x = A @ x + B @ u[t]
    y += rng.normal(size=y.shape) * [0.05, 0.5]   # noise levels that pull x0 differently per output
    D = np.zeros((2, 1))
    S = np.diag([1e3, 1e-3])
    E1, x01 = one_step((A, B, C, D, K, np.eye(2)), 1.0, IOData(u=u, y=y, Ts=1.0), True)
    E2, x02 = one_step((A, B, S @ C, S @ D, K @ np.linalg.inv(S), S @ S), 1.0, IOData(u=u, y=y @ S, Ts=1.0), True)
    np.testing.assert_allclose(x02, x01, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(E2 @ np.linalg.inv(S), E1, rtol=1e-6, atol=1e-9)


def test_short_record_scans_the_orders_it_supports():
    """A 100-sample record of a 5-input 3-output plant (the shape of DaISy's power plant half):
    orders 1..10 ask for more parameters and excitation than it holds, so the scan leaves out
    the top orders with a warning saying why and identifies a stable model from the rest, whose
    validation simulation fit is close to the true system's."""
    rng = np.random.default_rng(71)
    A, B, C = random_stable_system(rng, 3, 5, 3)
    u, y, _ = oe_record(rng, A, B, C, 200)
    est, val = IOData(u=u, y=y, Ts=1.0).split(0.5)
    with pytest.warns(RuntimeWarning, match=r"orders \d+\.\.10 left out of the scan.*too high"):
        res = ssest(est, range(1, 11))
    kept = [r["order"] for r in res.criteria["orders"]]
    assert kept == list(range(1, max(kept) + 1)) and 3 <= max(kept) < 10
    assert any("left out of the scan" in w for w in res.model.provenance["warnings"])
    assert np.all(np.abs(np.linalg.eigvals(res.model.A)) < 1)
    truth = StateSpaceModel(A=A, B=B, C=C, D=np.zeros((3, 5)), Ts=1.0)
    assert _sim_fit(res.model, val) > _sim_fit(truth, val) - 10.0


def test_pem_jacobian_above_the_limit_keeps_the_subspace_estimate_of_those_orders():
    """Many outputs make the PEM's dense Jacobian (N p rows by d columns) large: above
    ``pem_max_jacobian`` an order's PEM kinds are not fitted, its subspace estimate competes in
    their place, the note names the option, and the model stays close to the true system."""
    rng = np.random.default_rng(83)
    A, B, C = random_stable_system(rng, 3, 1, 8)
    u, y, _ = oe_record(rng, A, B, C, 1200)
    est, val = IOData(u=u, y=y, Ts=1.0).split(0.5)
    limit = pem_jacobian_entries(est.N, 1, 8, 2, False)  # orders 1 and 2 keep their PEM kinds
    assert pem_jacobian_entries(est.N, 1, 8, 3, False) > limit
    with pytest.warns(RuntimeWarning, match=r"PEM refinement not fitted at orders 3 to 6.*--pem-max-jacobian"):
        res = ssest(est, range(1, 7), feedthrough=False, pem_max_jacobian=limit)
    cands = res.criteria["candidates"]
    assert {c["kind"] for c in cands if c["order"] >= 3} == {"subspace"}
    assert {c["order"] for c in cands if c["kind"] == "subspace"} == set(range(1, 7))
    assert all(c["order"] <= 2 for c in cands if c["kind"] != "subspace")
    assert any("--pem-max-jacobian" in w for w in res.model.provenance["warnings"])
    if res.model.n >= 3:
        assert res.criteria["candidate_kind"] == "subspace" and not res.criteria["pem"]
    truth = StateSpaceModel(A=A, B=B, C=C, D=np.zeros((8, 1)), Ts=1.0)
    assert _sim_fit(res.model, val) > _sim_fit(truth, val) - 3.0
    # the default limit is far above this record: every shortlisted order gets its PEM kinds
    assert pem_jacobian_entries(est.N, 1, 8, 6, False) < SsestOptions().pem_max_jacobian
    with pytest.raises(IdentificationError, match="pem_max_jacobian must be >= 1"):
        ssest(est, 2, pem_max_jacobian=0)


def test_constant_channel_is_an_error_naming_it():
    """An input that never moves shows nothing of its dynamics (and no order passes the
    excitation check), an output that never moves has nothing to fit: the error names that
    channel instead of blaming the order (or giving a NaN fit)."""
    rng = np.random.default_rng(85)
    A, B, C = random_stable_system(rng, 3, 2, 2)
    u, y, _ = oe_record(rng, A, B, C, 600)
    data = IOData(u=np.column_stack([u, np.full(600, 2.5)]), y=y, Ts=1.0, input_names=["u1", "u2", "valve"])
    with pytest.raises(DataError, match=r"input 'valve' is constant \(always 2.5\)"):
        ssest(data, range(1, 5))
    stuck = IOData(u=u, y=np.column_stack([y, np.full(600, 7.0)]), Ts=1.0, output_names=["y1", "y2", "level"])
    with pytest.raises(IdentificationError, match=r"output 'level' is constant \(always 7\)"):
        ssest(stuck, range(1, 5))


def test_time_series_scans_one_structure_without_feedthrough():
    """A record with no input (an output-only time series): D has no column, so the order scan
    runs once and the rule says why, and the model is an innovations model of the series."""
    rng = np.random.default_rng(84)
    N = 1500
    e = rng.standard_normal((N, 2))
    y = lfilter([1.0], [1.0, -1.6, 0.8], e, axis=0) + 0.3 * e[:, ::-1]
    res = ssest(IOData(u=np.zeros((N, 0)), y=y, Ts=1.0), range(1, 5))
    assert len(res.criteria["orders"]) == 4
    assert res.criteria["feedthrough_rule"] == "feedthrough zero (the record has no input)"
    assert res.model.B.shape == (res.model.n, 0) and np.all(np.abs(np.linalg.eigvals(res.model.A)) < 1)
    # its simulation is zero: only the prediction kind is a candidate
    assert {c["kind"] for c in res.criteria["candidates"]} == {"prediction"}
    with pytest.raises(IdentificationError, match="focus 'simulation' needs an input"):
        ssest(IOData(u=np.zeros((N, 0)), y=y, Ts=1.0), 2, focus="simulation")


def test_multi_output_pem_minimises_the_determinant_criterion():
    """At the PEM optimum no re-weighting lowers det(E'E/N): a further pass from the result
    changes the determinant by less than the tolerance."""
    rng = np.random.default_rng(41)
    A, B, C = random_stable_system(rng, 2, 1, 2)
    u, y, _ = oe_record(rng, A, B, C, 1500)
    y = y + np.column_stack([0.3 * rng.normal(size=1500), 0.01 * rng.normal(size=1500)])
    sm = Subspace(u, y, (10, 20, 20)).model(2)
    f = pem(sm.A, sm.B, sm.C, sm.D, sm.K, u, y, 1.0, PemOptions(max_passes=8))
    g = pem(f.A, f.B, f.C, f.D, f.K, u, y, 1.0, PemOptions(max_passes=1))
    det = lambda fit: float(np.linalg.det(fit.residuals.T @ fit.residuals / len(fit.residuals)))  # noqa: E731
    assert f.passes >= 2
    assert det(g) >= det(f) * (1 - 1e-3)


def test_pem_search_is_bounded_by_iterations_not_time():
    rng = np.random.default_rng(51)
    A, B, C = random_stable_system(rng, 3, 1, 1)
    u, y, _ = oe_record(rng, A, B, C, 800)
    sm = Subspace(u, y, (10, 20, 20)).model(3)
    f = pem(sm.A, sm.B, sm.C, sm.D, sm.K, u, y, 1.0, PemOptions(max_iterations=2))
    assert f.nfev <= 2 and not f.budget_hit
    assert any("iteration limit" in n for n in f.notes)
    with pytest.raises(ValueError, match="max_iterations"):
        pem(sm.A, sm.B, sm.C, sm.D, sm.K, u, y, 1.0, PemOptions(max_iterations=0))


def test_offset_far_from_zero_is_warned_naming_the_channel():
    rng = np.random.default_rng(61)
    A, B, C = random_stable_system(rng, 2, 1, 1)
    u, y, _ = oe_record(rng, A, B, C, 600)
    data = IOData(u=u, y=y + 50.0 * y.std(), Ts=1.0, input_names=["flow"], output_names=["temperature"],
                  name="hx")
    msgs = offset_warnings(data)
    assert len(msgs) == 1 and "output 'temperature'" in msgs[0] and "--detrend" in msgs[0]
    assert offset_warnings(IOData(u=u, y=y, Ts=1.0)) == []
    with pytest.warns(RuntimeWarning, match="temperature.*--detrend"):
        res = ssest(data, 2, focus="prediction")
    assert any("temperature" in w for w in res.model.provenance["warnings"])


def test_noise_model_pem_reaches_the_true_innovation_variance_and_leaves_the_plant():
    """An ARMA(2, 1) disturbance with a near-unit pole (0.995): the PEM-refined noise model's
    one-step errors reach the true innovation variance (oracle: the generating e), at most the
    CVA start's, and the joined model simulates exactly as the plant alone (scipy's lfilter)."""
    rng = np.random.default_rng(7)
    N = 3000
    e = rng.standard_normal(N)
    v = lfilter([1.0, 0.3], np.poly([0.995, 0.6]), e)[:, None]
    opts = PemOptions(initial_state="zero")
    H0, nh, _ = noise_model(v, 6)
    (AH, CH, KH, Lam), info = refine_noise_model(H0, v, opts)
    assert nh >= 1 and info["noise_model_pem"] == "refined"
    assert abs(float(Lam[0, 0]) / float(np.var(e)) - 1.0) < 0.05
    assert max(abs(np.linalg.eigvals(AH))) > 0.98  # the near-unit disturbance pole is kept
    x = filter_states(H0[0] - H0[2] @ H0[1], H0[2], v)
    assert Lam[0, 0] <= np.mean((v - x @ H0[1].T) ** 2) * (1 + 1e-9)
    G = (np.array([[0.8]]), np.array([[1.0]]), np.array([[0.5]]), np.zeros((1, 1)))
    joined = join_noise_model(G, (AH, CH, KH, Lam))
    u = rng.standard_normal((200, 1))
    model = StateSpaceModel(A=joined[0], B=joined[1], C=joined[2], D=joined[3], Ts=1.0, K=joined[4],
                            noise_variance=joined[5])
    np.testing.assert_allclose(simulate(model, u)[:, 0], lfilter([0.0, 0.5], [1.0, -0.8], u[:, 0]), atol=1e-12)


@pytest.mark.parametrize("direct", [0.0, 1.5])
def test_feedthrough_auto_estimates_d_exactly_when_the_plant_has_one(direct):
    """Known truth: an order-2 plant with D = ``direct`` (0: the output is sampled before the input
    acts). The AIC choice estimates D when the plant has one, and the identified D is the true one;
    without one, D stays zero."""
    rng = np.random.default_rng(11)
    A, B, C = random_stable_system(rng, 2, 1, 1, rmin=0.5, rmax=0.85)
    N = 2000
    u = rng.normal(size=(N, 1))
    y = filter_states(A, B, u) @ C.T + direct * u + 0.05 * rng.normal(size=(N, 1))
    data = IOData(u=u, y=y, Ts=1.0, name="direct")
    res = ssest(data, range(1, 5))
    prov = res.model.provenance
    assert prov["feedthrough"] is (direct != 0.0), prov["feedthrough_rule"]
    assert "feedthrough (auto)" in prov["feedthrough_rule"] and "AIC" in prov["feedthrough_rule"]
    assert res.model.D[0, 0] == pytest.approx(direct, abs=0.02)
    fixed = ssest(data, range(1, 5), feedthrough=False)
    assert fixed.model.provenance["feedthrough"] is False and "given" in fixed.model.provenance["feedthrough_rule"]
    assert np.all(fixed.model.D == 0)


def test_feedthrough_option_is_checked():
    data = IOData(u=np.zeros((10, 1)), y=np.zeros((10, 1)), Ts=1.0)
    with pytest.raises(ValueError, match="feedthrough must be True, False or 'auto', found 'yes'"):
        ssest(data, 1, feedthrough="yes")


def _cand(order: int, kind: str, losses: list, noise_order: int = 0, status: str = "ok") -> Candidate:
    losses = [np.asarray(x, dtype=float) for x in losses]
    score = float(np.mean([x.sum() for x in losses])) if losses else float("inf")
    return Candidate(order, kind, [90.0], [90.0], [95.0], score, losses, 0.9, noise_order, status)


def test_merge_averages_the_folds_and_keeps_their_losses():
    """J of two folds is their mean; the folds' per-sample losses are kept side by side; a rejected
    fold rejects the candidate; the losses stay out of the candidate's dict (summary.json)."""
    merged = _merge([_cand(3, "prediction", [[0.04, 0.06]]), _cand(3, "prediction", [[0.1, 0.2]])])
    assert merged.score == pytest.approx(0.20)
    assert [x.tolist() for x in merged.losses] == [[0.04, 0.06], [0.1, 0.2]]
    assert "losses" not in merged.as_dict() and merged.as_dict()["score"] == pytest.approx(0.20)
    bad = _cand(3, "prediction", [], status="rejected: unstable (max |pole| 1.00100)")
    assert _merge([_cand(3, "prediction", [[0.1]]), bad]).status.startswith("rejected")


def test_sample_losses_sum_to_the_nmse_score_of_the_fits():
    """The per-sample losses of a comparison sum to J = mean over outputs of the simulation,
    1-step and k-step NMSE, (1 - fit / 100)^2 each."""
    rng = np.random.default_rng(5)
    y = rng.normal(size=(103, 2)) * [1.0, 30.0]
    c = Comparison(name="x", k=10, fit_sim=np.zeros(2), fit_1=np.zeros(2), fit_k=np.zeros(2),
                   y=y, y_sim=y + rng.normal(size=y.shape), y_1=y + 0.1 * rng.normal(size=y.shape),
                   y_k=y + 0.5 * rng.normal(size=y.shape), x0=np.zeros(1), t=np.arange(103.0))
    losses = sample_losses(c)
    nmse = lambda f: (1.0 - fit_percent(y, f) / 100.0) ** 2  # noqa: E731
    J = np.mean((nmse(c.y_sim) + nmse(c.y_1) + nmse(c.y_k)) / 3.0)
    assert losses.shape == (103,) and losses.sum() == pytest.approx(J, rel=1e-12)


def _ar1(rho: float, N: int, rng: np.random.Generator) -> np.ndarray:
    return lfilter([1.0], [1.0, -rho], rng.normal(size=N))


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.9, -0.5])
def test_variance_of_the_sum_of_a_correlated_series_matches_the_ar1_truth(rho):
    """AR(1) with unit innovations, 400 records of N = 2000: the mean estimate is the exact
    variance of the sum, (N + 2 sum_j (N - j) rho^j) / (1 - rho^2), times the Bartlett kernel's
    leading bias 1 - 2 rho / ((1 - rho^2) S) at Andrews' bandwidth S for the true rho, within 6 %
    (Monte Carlo and the bandwidth's estimation)."""
    rng = np.random.default_rng(11)
    N = 2000
    exact = (N + 2.0 * sum((N - j) * rho ** j for j in range(1, N))) / (1.0 - rho ** 2)
    S = 1.1447 * (4.0 * rho ** 2 / ((1.0 - rho) ** 2 * (1.0 + rho) ** 2) * N) ** (1.0 / 3.0)
    expected = exact * (1.0 - 2.0 * rho / ((1.0 - rho ** 2) * S)) if rho else exact
    estimates = [variance_of_sum(_ar1(rho, N, rng)) for _ in range(400)]
    assert np.mean(estimates) == pytest.approx(expected, rel=0.06)


def test_variance_of_the_sum_is_the_bartlett_sum_with_andrews_bandwidth():
    """Written out: rho by least squares, S = 1.1447 (4 rho^2 / ((1 - rho)^2 (1 + rho)^2) N)^(1/3),
    N (gamma_0 + 2 sum over 1 <= j < S of (1 - j / S) gamma_j), gamma_j = sum x_t x_(t-j) / N."""
    d = np.array([0.3, 0.5, 0.2, 0.6, 0.9, 0.4, 0.8, 1.0, 0.7, 0.5, 0.9, 1.2])
    x = d - d.mean()
    rho = sum(x[t] * x[t - 1] for t in range(1, 12)) / sum(x[t - 1] ** 2 for t in range(1, 12))
    S = 1.1447 * (4 * rho ** 2 / ((1 - rho) ** 2 * (1 + rho) ** 2) * 12) ** (1 / 3)
    gamma = [sum(x[t] * x[t - j] for t in range(j, 12)) / 12 for j in range(12)]
    expected = 12 * (gamma[0] + 2 * sum((1 - j / S) * gamma[j] for j in range(1, 12) if j < S))
    assert 1 < S < 11 and variance_of_sum(d) == pytest.approx(expected, rel=1e-9)
    assert variance_of_sum(np.full(7, 0.2)) == pytest.approx(0.0, abs=1e-24) and variance_of_sum(np.array([1.0])) == 0.0


def test_difference_standard_error_pairs_the_folds():
    """K folds: J_c - J_best is the mean over the folds of the summed loss differences, its
    standard error sqrt(sum of the folds' variances of those sums) / K."""
    rng = np.random.default_rng(3)
    best = _cand(6, "simulation", [rng.uniform(0.0, 0.01, 50), rng.uniform(0.0, 0.02, 60)])
    c = _cand(5, "prediction", [x + rng.normal(0.001, 0.002, x.size) for x in best.losses])
    d = [a - b for a, b in zip(c.losses, best.losses)]
    assert c.score - best.score == pytest.approx((d[0].sum() + d[1].sum()) / 2)
    assert difference_se(c, best) == pytest.approx(np.sqrt(variance_of_sum(d[0]) + variance_of_sum(d[1])) / 2)
    assert difference_se(best, best) == 0.0


def test_choose_takes_the_lowest_plant_order_within_one_standard_error_of_the_difference():
    rng = np.random.default_rng(7)
    base = [np.full(40, 0.0025), np.full(40, 0.0025)]                      # J 0.1
    best = _cand(6, "simulation", base, noise_order=4)                      # plant order 6
    # zero-mean differences of 0.003 per sample in a random order
    wiggle = lambda: 0.003 * rng.permutation(np.tile([1.0, -1.0], 20))  # noqa: E731
    # J + 0.004 from differences that spread by 0.003 per sample: well within its standard error
    near_pred = _cand(5, "prediction", [x + 0.0001 + wiggle() for x in base])
    # order 5 (8 states), J + 0.002, the same spread
    near_sim = _cand(5, "simulation", [x + 0.00005 + wiggle() for x in base], noise_order=3)
    # order 2: worse by 0.0005 in every sample, a small spread: beyond one standard error
    far = _cand(2, "prediction", [x + 0.0005 + rng.normal(0.0, 0.0001, 40) for x in base])
    rejected = _cand(1, "prediction", [], status="rejected: simulation not finite")
    cands = [best, near_pred, near_sim, far, rejected]
    chosen, rule = choose(cands)
    assert far.score - best.score > far.se_difference
    assert all(c.score - best.score <= c.se_difference for c in (near_pred, near_sim))
    assert chosen is near_sim, rule              # lowest plant order within one SE, then the lower J
    assert "lowest J 0.1 (order 6 simulation)" in rule and "order 5 simulation, 8 states" in rule
    alone, _ = choose([best, far])
    assert alone is best
    # the same mean difference as `far` but spread between the samples: within its standard error
    noisy = _cand(2, "prediction", [x + 0.0005 + 2.0 * wiggle() for x in base])
    assert noisy.score == pytest.approx(far.score, rel=0.01) and choose([best, noisy])[0] is noisy
    with pytest.raises(ValueError, match="every candidate was rejected"):
        choose([rejected])


def test_a_fold_that_is_hard_for_every_candidate_does_not_widen_the_choice():
    """Held-out parts of very different difficulty (here sevenfold in J for every candidate): a
    lower order that is 10 % worse in every sample stays out. The spread of the two fold scores
    (0.06, more than the whole difference) would have let it in."""
    rng = np.random.default_rng(2)
    best = _cand(6, "simulation", [0.0035 * rng.uniform(0.5, 1.5, 40), 0.0005 * rng.uniform(0.5, 1.5, 40)])
    lower = _cand(3, "prediction", [1.1 * x for x in best.losses])
    fold_spread = np.std([x.sum() for x in best.losses], ddof=1) / np.sqrt(2)
    assert lower.score - best.score < fold_spread
    chosen, _ = choose([best, lower])
    assert chosen is best and lower.score - best.score > lower.se_difference


def test_final_estimate_keeps_the_start_with_the_lower_focus_criterion():
    """The chosen candidate is refined on the whole record from its cross-validation fit and from
    the whole record's subspace estimate; the kept one has the lower criterion of its kind."""
    from kf_estimator.identification.refine import Fitted
    from kf_estimator.identification.ssest import focus_loss

    data, *_ = _drifting_record(3, 1200)
    res = ssest(data, range(1, 5))
    pem_info = res.criteria["pem"]
    starts = pem_info["starts"]
    assert set(starts) == {"warm start", "subspace start"}
    assert starts[pem_info["start"]] == min(starts.values())
    m = res.model
    n_noise = res.model.provenance["noise_model_order"]
    kept = Fitted(m.A, m.B, m.C, m.D, m.K, m.noise_variance, m.Ts, res.criteria["candidate_kind"], "", res.residuals,
                  np.zeros(m.n), noise_order=n_noise)
    assert np.isclose(focus_loss(kept, data, m.provenance["initial_state"] == "estimate"), starts[pem_info["start"]],
                      rtol=1e-6)
