"""Known-truth experiments for the identification tests (seed 001 UAV, seed 000 robot arm).

Imported by test_greybox.py, test_uncertainty.py (pytest puts test/ on sys.path).
"""
from __future__ import annotations

import numpy as np
from scipy.signal import butter, lfilter, max_len_seq

from kf_estimator.data.dataset import IOData
from kf_estimator.identification.simulate import simulate
from kf_estimator.identification.structures import robot_arm_flexible, uav_lateral
from kf_estimator.model.discretise import discretise

UAV_N = 13900          # 139 s at 100 Hz
UAV_HOLD = 50          # PRBS clock: 0.5 s


def prbs(n: int, hold: int, seed: int, nbits: int = 7) -> np.ndarray:
    """+-1 m PRBS set point (scipy max_len_seq) held ``hold`` samples, repeated to n samples."""
    rng = np.random.default_rng(seed)
    state = rng.integers(0, 2, nbits)
    state[0] = 1  # never the all-zero state
    seq = max_len_seq(nbits, state=state)[0]
    return np.resize(np.repeat(2.0 * seq - 1.0, hold), n)


def uav_truth():
    """(rho (8,), model) of the seed-001 lateral model with unit position DC gain."""
    rho = uav_lateral.seed_truth()
    return rho, uav_lateral.structure(initial=rho).model(rho)


def uav_records(noise_seed: int, n_records: int = 3, N: int = UAV_N) -> list[IOData]:
    """Three PRBS experiments (set point -> position, acceleration) with noise V = diag(1.83e-7, 6.83e-3)."""
    _, model = uav_truth()
    rng = np.random.default_rng(noise_seed)
    sd = np.sqrt(np.diag(uav_lateral.V))
    out = []
    for k in range(n_records):
        u = prbs(N, UAV_HOLD, seed=k + 1).reshape(-1, 1)
        y = simulate(model, u) + rng.standard_normal((N, 2)) * sd
        out.append(IOData(u=u, y=y, Ts=uav_lateral.TS, input_names=["position_setpoint"],
                          output_names=["position", "acceleration"], name=f"prbs{k + 1}"))
    return out


ARM_TS = 0.005
#: true parameters for the arm test: the seed's physical initial guess scaled by these factors
ARM_FACTORS = np.array([0.9, 1.1, 0.95, 1.05, 1.1, 0.9, 1.05, 0.95, 1.1, 0.9, 1.05])
ARM_R = np.array([2.0, 0.2, 5.0, 50.0, 500.0])
ARM_NOISE_SCALE = 0.01  # data noise: Rw and Ry both x 0.01 (K unchanged, innovations 100x smaller)


def arm_truth() -> np.ndarray:
    """All 16 true parameter values (k31..k5, r1..r5) in structure order."""
    g = robot_arm_flexible.structure().values()
    return np.r_[g[:11] * ARM_FACTORS, ARM_R]


def arm_record(N: int = 3000, seed: int = 0) -> IOData:
    """Torque (multisine 1-40 Hz, peak 1 N m, plus a 1 Hz-filtered square wave of 1 N m) ->
    motor speed, simulated from the continuous structure with its noise (Van Loan sampling)."""
    st = robot_arm_flexible.structure()
    truth = arm_truth()
    mc = st.model(truth)
    rng = np.random.default_rng(seed)
    t = np.arange(N) * ARM_TS
    f = np.arange(1, 41)
    u = np.sum(np.sin(2 * np.pi * f[:, None] * t[None, :] + rng.uniform(0, 2 * np.pi, (len(f), 1))), axis=0)
    u = u / np.max(np.abs(u))
    b, a = butter(1, 1.0, fs=1 / ARM_TS)
    u = u + lfilter(b, a, np.sign(np.sin(2 * np.pi * 0.25 * t)))
    s = ARM_NOISE_SCALE
    proc = mc.with_changes(K=None, noise_variance=None, Q=s * np.diag(truth[11:]), R=s * np.eye(1), G=np.eye(5))
    md = discretise(proc, ARM_TS)
    w = rng.multivariate_normal(np.zeros(5), md.Q, size=N)
    v = rng.standard_normal(N) * np.sqrt(md.R[0, 0])
    x, y = np.zeros(5), np.zeros(N)
    for k in range(N):
        y[k] = (md.C @ x)[0] + v[k]
        x = md.A @ x + md.B[:, 0] * u[k] + w[k]
    return IOData(u=u, y=y, Ts=ARM_TS, input_names=["torque"], output_names=["motor_speed"], name="arm_sim")
