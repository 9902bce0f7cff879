"""ssest on measured DaISy data: first half estimation, second half validation.

Flexible robot arm (96-009), and the sets where the one-step AIC choice ruins the simulation
(CD-player arm 96-007, 2 in / 2 out; heat exchanger 97-002): the default (cross-validated
candidates) against the former default (AIC order, prediction focus) in the same run.

The record is one period of a periodic excitation in steady state, so the estimation data
start from a non-zero state: the default ``initial_state="auto"`` estimates x0 (as MATLAB's 'auto'
does here), because the n extra parameters lower the AIC by far more than their penalty.
Validation is MATLAB ``compare``: simulation from the initial state that best fits the
validation record, fit = NRMSE per output.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kf_estimator.data.dataset import IOData
from kf_estimator.identification.metrics import fit_percent
from kf_estimator.identification.simulate import estimate_initial_state, simulate
from kf_estimator.identification.ssest import ssest

DAISY = Path(__file__).resolve().parents[2] / "shared/data/daisy"
ROBOT_ARM = DAISY / "robot_arm.csv"

pytestmark = pytest.mark.skipif(not ROBOT_ARM.is_file(),
                                reason=f"DaISy robot-arm data not found at {ROBOT_ARM} (kept outside the repo)")


def _halves(file: str, ins: list[str], outs: list[str]) -> tuple[IOData, IOData]:
    path = DAISY / file
    if not path.is_file():
        pytest.skip(f"DaISy data not found at {path} (kept outside the repo)")
    from kf_estimator.data.csv_reader import read_csv
    return read_csv(path, ins, outs, ts=1.0).split(0.5)


def _fits(model, val: IOData) -> tuple[float, float]:
    """(simulation, one-step) validation fit, mean over the outputs (x0 by least squares)."""
    from kf_estimator.identification.validation import compare
    c = compare(model, val, k=10)
    return float(np.mean(c.fit_sim)), float(np.mean(c.fit_1))


@pytest.mark.parametrize("file,ins,outs", [
    ("cd_player_arm.csv", ["u1", "u2"], ["y1", "y2"]),
    ("heat_exchanger.csv", ["flow"], ["temperature"]),
])
def test_default_simulates_far_better_than_the_one_step_aic_choice(file, ins, outs):
    """The former default's (AIC order, prediction focus, no feedthrough) simulation fits are 15 %
    (CD player, a pole at 0.99987) and -15 % (heat exchanger); the cross-validated default must
    not be ruined by such poles, and keep the one-step fit (within 1 point)."""
    import warnings
    est, val = _halves(file, ins, outs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the heat exchanger's offset warning
        new = ssest(est, range(1, 11))
        old = ssest(est, range(1, 11), selection="aic", focus="prediction", feedthrough=False)
    (sim_new, one_new), (sim_old, one_old) = _fits(new.model, val), _fits(old.model, val)
    assert sim_new >= sim_old + 20.0, (sim_new, sim_old, new.criteria["selection_rule"])
    assert _stable(new.model.A)
    assert one_new >= one_old - 1.0, (one_new, one_old)


@pytest.fixture(scope="module")
def robot_arm() -> tuple[IOData, IOData]:
    d = np.loadtxt(ROBOT_ARM, delimiter=",", skiprows=1)
    data = IOData(u=d[:, :1], y=d[:, 1:], Ts=1.0, input_names=["torque"], output_names=["acceleration"],
                  name="robot_arm")
    return data.split(0.5)


def _validation_fit(model, val: IOData) -> float:
    x0 = estimate_initial_state(model, val.u, val.y)
    return float(fit_percent(val.y, simulate(model, val.u, x0=x0))[0])


def _stable(A: np.ndarray) -> bool:
    return bool(np.max(np.abs(np.linalg.eigvals(A))) < 1.0)


def test_robot_arm_order_sweep_is_stable_and_fits_validation(robot_arm):
    est, val = robot_arm
    res = ssest(est, range(1, 11))
    model = res.model
    assert model.provenance["initial_state"] == "estimate"
    rows = res.criteria["orders"]
    assert [r["order"] for r in rows] == list(range(1, 11))
    assert all(r["stable"] for r in rows), [(r["order"], r["stable"]) for r in rows]
    assert _stable(model.A) and model.provenance["stable"]
    fit = _validation_fit(model, val)
    old = _validation_fit(ssest(est, range(1, 11), selection="aic", focus="prediction", feedthrough=False).model,
                          val)
    assert fit >= 97.0 and fit >= old - 0.5, (
        f"validation simulation fit {fit:.2f} % (former default {old:.2f} %) at chosen order "
        f"{res.criteria['chosen_order']}")


@pytest.mark.parametrize("order", [7, 8])
def test_robot_arm_orders_where_other_n4sid_go_unstable(robot_arm, order):
    est, val = robot_arm
    res = ssest(est, order)
    assert _stable(res.model.A)
    assert _stable(res.model.A - res.model.K @ res.model.C)
    assert _validation_fit(res.model, val) > 90.0
