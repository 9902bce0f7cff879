"""ssest on the DaISy flexible robot arm (96-009): real data, first half estimation, second half validation.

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
    assert fit >= 97.5, f"validation simulation fit {fit:.2f} % at chosen order {res.criteria['chosen_order']}"


@pytest.mark.parametrize("order", [7, 8])
def test_robot_arm_orders_where_other_n4sid_go_unstable(robot_arm, order):
    est, val = robot_arm
    res = ssest(est, order)
    assert _stable(res.model.A)
    assert _stable(res.model.A - res.model.K @ res.model.C)
    assert _validation_fit(res.model, val) > 90.0
