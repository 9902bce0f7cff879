"""Seed 001's multi-rotor UAV: closed-loop lateral dynamics, set point in, position and acceleration out.

The truth is the seed's identified discrete model (Ts = 10 ms) made physically consistent::

    Gp(z) = rho5 / D(z)                               set point (m) -> lateral position (m)
    Ga(z) = (rho6 z^2 + rho7 z + rho8) / D(z)          set point (m) -> lateral acceleration (m/s^2)
    D(z)  = z^4 + rho1 z^3 + rho2 z^2 + rho3 z + rho4

* unit position DC gain: Gp(1) = rho5 / D(1) = 1, i.e. rho4 = rho5 - (1 + rho1 + rho2 + rho3)
  (the printed values give D(1) = 0.0000, a pole at z = 1; the change of rho4 is 1.3e-6,
  0.001 of its standard deviation);
* acceleration = second difference of position: rho6 z^2 + rho7 z + rho8 = rho5 (z - 1)^2 / Ts^2,
  i.e. a[k] = (p[k+2] - 2 p[k+1] + p[k]) / Ts^2 exactly: the central second difference
  about k+1 (the seed's numerator degrees, 0 for position and 2 for acceleration over the
  same 4th-order denominator, leave no other exact choice). This gives rho6 = rho8 = 0.01332,
  rho7 = -0.02664. The printed values (-0.01397, 0.02786, -0.01389) are the same polynomial
  times -1.046: a double zero at z = 1 and a gain 4.6 % (about 4 std) larger with the opposite sign, i.e. the seed's
  acceleration channel had the opposite axis sign. Here the sign follows physics:
  rotating the IMU's specific force to NED gives +y acceleration for +y motion.

Realisation (the seed's ``ss(tf(...))`` form): A first row (-rho1, -rho2/2, -rho3/2, -rho4),
sub-diagonal (2, 1, 0.5), B = (0.125, 0, 0, 0)', C = [0 0 0 8 rho5; 0 4 rho6 4 rho7 8 rho8].

The experiment: 139 s at 100 Hz; the set point stays at 0 for a quiet segment, then
follows a PRBS (``scipy.signal.max_len_seq``, 7 bits, 127 bits of 1 s each, levels
+-amplitude), then returns to 0. Process noise w = B q (q white, set-point-equivalent
gusts), measurement noise v ~ N(0, V), V = diag(1.83e-7 m^2, 6.83e-3 (m/s^2)^2) (seed 001).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import dlsim, max_len_seq
from scipy.spatial.transform import Rotation

from ..data.dataset import IOData
from ..model.statespace import Parameter, Signal, StateSpaceModel
from .simulation import Simulation

TS = 0.01
DURATION = 139.0
#: standard gravity (m/s^2)
GRAVITY = 9.80665
#: rho1..rho8 as printed in seed 001 (value, std)
SEED001_RHO = {
    "rho1": (-3.8599, 0.0016), "rho2": (5.5895, 0.0048), "rho3": (-3.5991, 0.0047),
    "rho4": (0.8695, 0.0015), "rho5": (1.332e-6, 1.4e-8), "rho6": (-1.397e-2, 1.6e-4),
    "rho7": (2.786e-2, 3.2e-4), "rho8": (-1.389e-2, 1.6e-4),
}
#: measurement noise covariance V (position m^2, acceleration (m/s^2)^2), seed 001
MEASUREMENT_COVARIANCE = np.diag([1.83e-7, 6.83e-3])


def consistent_rho(ts: float = TS) -> dict[str, float]:
    """rho1..rho8 of the truth model: the printed ones with rho4 and rho6..rho8 made consistent."""
    rho = {k: v for k, (v, _s) in SEED001_RHO.items()}
    r5 = rho["rho5"]
    rho["rho4"] = r5 - (1.0 + rho["rho1"] + rho["rho2"] + rho["rho3"])
    rho["rho6"], rho["rho7"], rho["rho8"] = r5 / ts ** 2, -2.0 * r5 / ts ** 2, r5 / ts ** 2
    return rho


def truth_model(process_std: float = 0.01, ts: float = TS) -> StateSpaceModel:
    """The discrete truth (4 states) with its noise: G = B, Q = process_std^2 (m^2), R = V."""
    rho = consistent_rho(ts)
    A = np.array([
        [-rho["rho1"], -rho["rho2"] / 2.0, -rho["rho3"] / 2.0, -rho["rho4"]],
        [2.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 0.5, 0.0],
    ])
    B = np.array([[0.125], [0.0], [0.0], [0.0]])
    C = np.array([
        [0.0, 0.0, 0.0, 8.0 * rho["rho5"]],
        [0.0, 4.0 * rho["rho6"], 4.0 * rho["rho7"], 8.0 * rho["rho8"]],
    ])
    stds = {k: s for k, (_v, s) in SEED001_RHO.items()}
    return StateSpaceModel(
        A=A, B=B, C=C, D=np.zeros((2, 1)), Ts=ts,
        G=B.copy(), Q=np.array([[process_std ** 2]]), R=MEASUREMENT_COVARIANCE.copy(),
        inputs=[Signal("setpoint_y", "m")],
        outputs=[Signal("position_y", "m"), Signal("acceleration_y", "m/s^2")],
        name="uav_lateral_truth",
        parameters=[Parameter(k, float(v), stds[k]) for k, v in rho.items()],
        polynomial={"type": "tf",
                    "denominator": [1.0, rho["rho1"], rho["rho2"], rho["rho3"], rho["rho4"]],
                    "numerators": [[rho["rho5"]], [rho["rho6"], rho["rho7"], rho["rho8"]]]},
        provenance={"method": "kf_estimator.demo.uav_sim truth (seed 001 made consistent)"},
    )


def prbs_setpoint(seed: int, amplitude: float = 0.5, ts: float = TS, duration: float = DURATION,
                  quiet: float = 8.0, bit_time: float = 1.0, nbits: int = 7) -> np.ndarray:
    """Set point (m) on the grid k ts: 0 for ``quiet`` s, then a maximum-length PRBS of
    2^nbits - 1 bits of ``bit_time`` s at +-``amplitude``, then 0 to the end.

    ``seed`` picks the initial shift-register state (never all zeros), so different seeds
    give different (shifted) sequences.
    """
    n = int(round(duration / ts))
    state = np.random.default_rng(seed).integers(0, 2, nbits)
    if not state.any():
        state[0] = 1
    bits = max_len_seq(nbits, state=state)[0]
    per_bit = int(round(bit_time / ts))
    levels = amplitude * (2.0 * np.repeat(bits.astype(float), per_bit) - 1.0)
    start = int(round(quiet / ts))
    if start + len(levels) > n:
        raise ValueError(f"PRBS of {len(levels) * ts:g} s after {quiet:g} s quiet does not fit in {duration:g} s")
    out = np.zeros(n)
    out[start:start + len(levels)] = levels
    return out


@dataclass(frozen=True)
class ImuSamples:
    """IMU content per sample: body FRD specific force (N, 3) m/s^2, quaternion body->NED (N, 4)
    as (x, y, z, w), body angular rate (N, 3) rad/s."""

    specific_force: np.ndarray
    quaternion: np.ndarray
    angular_velocity: np.ndarray


def imu_samples(accel_true: np.ndarray, accel_measured: np.ndarray, ts: float = TS) -> ImuSamples:
    """IMU messages of a hovering quadrotor accelerating laterally (NED, body FRD).

    Roll phi = atan(a / g) tilts the thrust to produce the true lateral acceleration a
    (no vertical or longitudinal acceleration). The specific force f = a - g_vec
    (g_vec = (0, 0, g) in NED) of the *measured* acceleration is expressed in body axes,
    f_b = R_bw f_w, so rotating it back with the quaternion (body -> NED) gives
    (0, measured a, -g): the y component is the lateral acceleration plus noise.
    """
    roll = np.arctan2(accel_true, GRAVITY)
    rot = Rotation.from_euler("x", roll[:, None])
    f_world = np.column_stack([np.zeros_like(accel_measured), accel_measured,
                               np.full_like(accel_measured, -GRAVITY)])
    f_body = rot.inv().apply(f_world)
    rate = np.zeros((len(roll), 3))
    rate[:, 0] = np.gradient(roll, ts)
    return ImuSamples(specific_force=f_body, quaternion=rot.as_quat(), angular_velocity=rate)


def simulate(setpoint: np.ndarray, *, seed: int, process_std: float = 0.01, ts: float = TS,
             name: str = "uav") -> Simulation:
    """Run the truth model on ``setpoint`` (N,) m.

    data: u = set point (N, 1) m, y = measured (position m, acceleration m/s^2) (N, 2);
    x (N, 4) true states; truth: "y" noise-free outputs (N, 2), "setpoint", "roll" (N,) rad
    and the IMU content of :func:`imu_samples`: "specific_force", "quaternion", "angular_velocity".
    """
    model = truth_model(process_std, ts)
    setpoint = np.asarray(setpoint, dtype=float).reshape(-1)
    n = len(setpoint)
    rng = np.random.default_rng(seed)
    q = process_std * rng.standard_normal(n)
    v = rng.multivariate_normal(np.zeros(2), model.R, size=n, method="cholesky")
    _t, Y, X = dlsim((model.A, model.B, model.C, model.D, ts), setpoint + q)
    Ym = Y + v
    imu = imu_samples(Y[:, 1], Ym[:, 1], ts)
    data = IOData(
        u=setpoint[:, None], y=Ym, Ts=ts, input_names=["setpoint_y"],
        output_names=["position_y", "acceleration_y"], input_units=["m"], output_units=["m", "m/s^2"],
        name=name, source="kf_estimator.demo.uav_sim", meta={"seed": seed},
    )
    truth = {"y": Y, "setpoint": setpoint, "roll": np.arctan2(Y[:, 1], GRAVITY),
             "specific_force": imu.specific_force, "quaternion": imu.quaternion,
             "angular_velocity": imu.angular_velocity}
    return Simulation(data=data, x=X, truth=truth)


def simulate_prbs(index: int, **kwargs: Any) -> Simulation:
    """Experiment ``index`` (1, 2: estimation; 3: validation): PRBS seed = index, noise seed = 100 + index."""
    if index not in (1, 2, 3):
        raise ValueError(f"UAV experiment index must be 1, 2 or 3, found {index!r}")
    return simulate(prbs_setpoint(index), seed=100 + index, name=f"uav_prbs{index}", **kwargs)


def position_dc_gain(model: StateSpaceModel) -> float:
    """Steady-state position / set point of ``model``: C1 (I - A)^-1 B."""
    return float((model.C[0] @ np.linalg.solve(np.eye(model.n) - model.A, model.B))[0])


__all__ = ["GRAVITY", "MEASUREMENT_COVARIANCE", "SEED001_RHO", "ImuSamples", "consistent_rho", "imu_samples",
           "position_dc_gain", "prbs_setpoint", "simulate", "simulate_prbs", "truth_model"]
