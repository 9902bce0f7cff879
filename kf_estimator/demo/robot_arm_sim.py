"""Seed 000's industrial robot arm: the nonlinear three-mass flexible model under a speed loop.

States (SI units)::

    x1 = qm - qg   gear-box torsion (rad)        x3 = qm'  motor speed (rad/s)
    x2 = qg - qa   arm-link torsion (rad)        x4 = qg'  gear speed  (rad/s)
                                                 x5 = qa'  arm speed   (rad/s)

    tau_s = kg1 x1 + kg3 x1^3                                   gear-box spring (N m)
    tau_f = Fv x3 + (Fc + Fcs / cosh(alpha x3)) tanh(beta x3)   motor friction  (N m)
    x1' = x3 - x4          x3' = (-tau_s - dg (x3 - x4) - tau_f + u) / Jm
    x2' = x4 - x5          x4' = (tau_s + dg (x3 - x4) - ka x2 - da (x4 - x5)) / Jg
                           x5' = (ka x2 + da (x4 - x5)) / Ja
    y = x3 (motor speed, rad/s), u = motor torque (N m); Jm = J am, Jg = J ag, Ja = J (1 - am - ag)

The experiment (seed 000): a PI speed controller running at 200 Hz tracks a reference speed;
its torque is held constant over each 5 ms period (zero-order hold) while the plant is
integrated at 2 kHz (ten fixed RK4 steps per period). The record is the held torque and the
motor speed sampled at the controller instants (Ts = 5 ms), so a linear model identified
from it is exactly the zero-order-hold discretisation of the plant's linearisation, up to
the friction / spring nonlinearity and the noise.

Fixed-step RK4 rather than ``scipy.integrate.solve_ivp``: the torque is piecewise constant
with a break every 5 ms, so an adaptive solver would be restarted 200 times a second and
its step sequence would depend on tolerances; ten RK4 steps of 0.5 ms per period are
deterministic, cheap and accurate (the fastest linearised mode, friction at rest, is
-648 rad/s: |lambda h| = 0.32, far inside RK4's stability region; the tests compare against
the exact ZOH solution of the linear case).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy import signal

from ..data.dataset import IOData
from ..model.statespace import Signal, StateSpaceModel
from .simulation import Simulation

#: controller / record sample time (s) and integration sub-steps per sample
TS = 0.005
SUBSTEPS = 10
#: length of each experiment (s)
DURATION = 10.0


@dataclass(frozen=True)
class ArmParameters:
    """Physical parameters of the arm (seed 000, "Modeling an Industrial Robot Arm").

    Friction Fv (N m s/rad), Fc, Fcs (N m), alpha, beta (s/rad); total inertia J (kg m^2)
    split by am, ag; springs kg1 (N m/rad), kg3 (N m/rad^3), ka (N m/rad); dampers dg, da
    (N m s/rad).
    """

    Fv: float = 0.00986347
    Fc: float = 0.743026
    Fcs: float = 3.986285
    alpha: float = 3.240151
    beta: float = 0.799435
    J: float = 0.032917
    am: float = 0.179110
    ag: float = 0.612062
    kg1: float = 20.592698
    kg3: float = 0.0
    dg: float = 0.0624181
    ka: float = 20.230721
    da: float = 0.00987528

    @property
    def Jm(self) -> float:
        """Motor inertia (kg m^2)."""
        return self.J * self.am

    @property
    def Jg(self) -> float:
        """Gear-box inertia (kg m^2)."""
        return self.J * self.ag

    @property
    def Ja(self) -> float:
        """Arm inertia (kg m^2)."""
        return self.J * (1.0 - self.am - self.ag)

    def without_friction_nonlinearity(self) -> "ArmParameters":
        """The same arm with only viscous friction (Fc = Fcs = 0) and a linear spring (kg3 = 0)."""
        return replace(self, Fc=0.0, Fcs=0.0, kg3=0.0)


@dataclass(frozen=True)
class SpeedController:
    """Discrete PI speed controller: u[k] = kp e[k] + i[k], i[k+1] = i[k] + ki Ts e[k].

    kp (N m s/rad), ki (N m/rad), torque_limit (N m; the integrator is frozen while the
    torque is clipped, i.e. conditional-integration anti-windup).
    """

    kp: float
    ki: float
    torque_limit: float = 30.0

    @classmethod
    def design(cls, params: ArmParameters, crossover: float = 30.0, torque_limit: float = 30.0) -> "SpeedController":
        """Rigid-body PI design: kp = J wc, integral time 4 / wc (wc rad/s).

        With the default wc = 30 rad/s the loop (with the 5 ms ZOH) has about 65 degrees of
        phase margin and a closed-loop bandwidth of about 3 Hz, below the 9 and 11.5 Hz
        flexible modes.
        """
        kp = params.J * crossover
        return cls(kp=kp, ki=kp * crossover / 4.0, torque_limit=torque_limit)


def spring_torque(x1: float, p: ArmParameters) -> float:
    """Gear-box spring torque tau_s (N m) at torsion x1 (rad)."""
    return p.kg1 * x1 + p.kg3 * x1 ** 3


def friction_torque(x3: float, p: ArmParameters) -> float:
    """Motor friction torque tau_f (N m) at motor speed x3 (rad/s)."""
    return p.Fv * x3 + (p.Fc + p.Fcs / math.cosh(p.alpha * x3)) * math.tanh(p.beta * x3)


def derivative(x: np.ndarray, u: float, p: ArmParameters) -> np.ndarray:
    """d/dt of the state (6,) = (x1..x5, qm) for motor torque ``u`` (N m); qm' = x3."""
    x1, x2, x3, x4, x5 = x[0], x[1], x[2], x[3], x[4]
    tau_s = spring_torque(x1, p)
    tau_g = tau_s + p.dg * (x3 - x4)
    tau_a = p.ka * x2 + p.da * (x4 - x5)
    return np.array([
        x3 - x4,
        x4 - x5,
        (-tau_g - friction_torque(x3, p) + u) / p.Jm,
        (tau_g - tau_a) / p.Jg,
        tau_a / p.Ja,
        x3,
    ])


def rk4_step(x: np.ndarray, u: float, h: float, p: ArmParameters) -> np.ndarray:
    """One classical Runge-Kutta step of ``h`` seconds with ``u`` held."""
    k1 = derivative(x, u, p)
    k2 = derivative(x + 0.5 * h * k1, u, p)
    k3 = derivative(x + 0.5 * h * k2, u, p)
    k4 = derivative(x + h * k3, u, p)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def linear_model(p: ArmParameters = ArmParameters(), speed: float = 0.0, torsion: float = 0.0) -> StateSpaceModel:
    """Continuous linearisation (5 states) at motor speed ``speed`` (rad/s), gear torsion ``torsion`` (rad).

    The friction enters through d tau_f / d x3 at ``speed``; for the seed's grey-box start
    (``sysGRini``: k33 = b (dg + Fv)) linearise :meth:`ArmParameters.without_friction_nonlinearity`.
    No noise description (add Q/R or K before saving it as a model file).
    """
    c = p.alpha * speed
    dtanh = p.beta / math.cosh(p.beta * speed) ** 2
    dfric = (p.Fv + (p.Fc + p.Fcs / math.cosh(c)) * dtanh
             - p.Fcs * p.alpha * math.tanh(c) / math.cosh(c) * math.tanh(p.beta * speed))
    ks = p.kg1 + 3.0 * p.kg3 * torsion ** 2
    A = np.array([
        [0.0, 0.0, 1.0, -1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0, -1.0],
        [-ks / p.Jm, 0.0, -(p.dg + dfric) / p.Jm, p.dg / p.Jm, 0.0],
        [ks / p.Jg, -p.ka / p.Jg, p.dg / p.Jg, -(p.dg + p.da) / p.Jg, p.da / p.Jg],
        [0.0, p.ka / p.Ja, 0.0, p.da / p.Ja, -p.da / p.Ja],
    ])
    B = np.array([[0.0], [0.0], [1.0 / p.Jm], [0.0], [0.0]])
    C = np.array([[0.0, 0.0, 1.0, 0.0, 0.0]])
    return StateSpaceModel(
        A=A, B=B, C=C, D=np.zeros((1, 1)), Ts=None,
        inputs=[Signal("torque", "N m")], outputs=[Signal("motor_speed", "rad/s")],
        name="robot_arm_linearised",
        provenance={"method": "analytic linearisation of kf_estimator.demo.robot_arm_sim",
                    "operating_point": {"motor_speed": speed, "torsion": torsion}},
    )


# -- reference signals ---------------------------------------------------------------------
def schroeder_multisine(t: np.ndarray, freqs: np.ndarray, peak: float) -> np.ndarray:
    """Equal-amplitude multisine at ``freqs`` (Hz) with Schroeder phases, scaled to max |r| = ``peak``.

    Schroeder phases phi_k = -pi k (k - 1) / K give a low crest factor for a flat spectrum.
    """
    K = len(freqs)
    k = np.arange(1, K + 1)
    phases = -np.pi * k * (k - 1) / K
    r = np.sin(2.0 * np.pi * np.outer(t, freqs) + phases).sum(axis=1)
    return peak * r / np.max(np.abs(r))


def estimation_reference(ts: float = TS, duration: float = DURATION) -> np.ndarray:
    """Seed 000's estimation reference (rad/s) on the grid k ts, k < duration / ts.

    A flat-spectrum multisine at 0.1 Hz spacing over 1-40 Hz, peak 16 rad/s (faded in over
    0.25 s), on top of a 0.2 Hz square wave of amplitude 20 rad/s low-pass filtered at 1 Hz
    (second-order Butterworth).
    """
    n = int(round(duration / ts))
    t = ts * np.arange(n)
    freqs = np.arange(10, 401) * 0.1
    fade = np.clip(t / 0.25, 0.0, 1.0)
    multisine = schroeder_multisine(t, freqs, 16.0) * (0.5 - 0.5 * np.cos(np.pi * fade))
    b, a = signal.butter(2, 1.0, fs=1.0 / ts)
    square = signal.lfilter(b, a, 20.0 * signal.square(2.0 * np.pi * 0.2 * t))
    return multisine + square


def validation_reference(ts: float = TS, duration: float = DURATION) -> np.ndarray:
    """Seed 000's validation reference (rad/s): sines at 0.1, 0.3, 0.5 Hz, peak 40 rad/s."""
    n = int(round(duration / ts))
    t = ts * np.arange(n)
    r = np.sin(2.0 * np.pi * np.outer(t, [0.1, 0.3, 0.5])).sum(axis=1)
    return 40.0 * r / np.max(np.abs(r))


# -- the experiment ------------------------------------------------------------------------
@dataclass(frozen=True)
class ArmNoise:
    """Sensor noise standard deviations: motor speed (rad/s) and recorded torque (N m)."""

    speed: float = 0.1
    torque: float = 0.01


def simulate(reference: np.ndarray, *, seed: int, params: ArmParameters = ArmParameters(),
             controller: SpeedController | None = None, noise: ArmNoise = ArmNoise(),
             ts: float = TS, substeps: int = SUBSTEPS, name: str = "robot_arm") -> Simulation:
    """Run the speed-controlled arm on ``reference`` (N,) rad/s sampled every ``ts`` s.

    Returns a :class:`Simulation` whose data has u = recorded torque (N, 1) N m (applied
    torque + noise) and y = measured motor speed (N, 1) rad/s; x (N, 5) true states at the
    sample instants; truth: "y" noise-free speed, "u" applied torque, "reference",
    "position" motor angle qm (rad), "saturated" (bool) where the torque was clipped.
    """
    reference = np.asarray(reference, dtype=float).reshape(-1)
    ctrl = controller or SpeedController.design(params)
    rng = np.random.default_rng(seed)
    n = len(reference)
    speed_noise = noise.speed * rng.standard_normal(n)
    torque_noise = noise.torque * rng.standard_normal(n)
    h = ts / substeps
    x = np.zeros(6)
    X = np.empty((n, 6))
    U = np.empty(n)
    Ymeas = np.empty(n)
    saturated = np.zeros(n, dtype=bool)
    integ = 0.0
    for k in range(n):
        X[k] = x
        Ymeas[k] = x[2] + speed_noise[k]
        e = reference[k] - Ymeas[k]
        u = ctrl.kp * e + integ
        if abs(u) > ctrl.torque_limit:
            u = math.copysign(ctrl.torque_limit, u)
            saturated[k] = True
        else:
            integ += ctrl.ki * ts * e
        U[k] = u
        for _ in range(substeps):
            x = rk4_step(x, u, h, params)
    data = IOData(
        u=(U + torque_noise)[:, None], y=Ymeas[:, None], Ts=ts,
        input_names=["torque"], output_names=["motor_speed"],
        input_units=["N m"], output_units=["rad/s"], name=name,
        source="kf_estimator.demo.robot_arm_sim", meta={"seed": seed},
    )
    truth = {"y": X[:, 2:3].copy(), "u": U, "reference": reference, "position": X[:, 5].copy(),
             "saturated": saturated}
    return Simulation(data=data, x=X[:, :5].copy(), truth=truth)


def simulate_estimation(seed: int = 0, **kwargs: Any) -> Simulation:
    """The estimation experiment (multisine + filtered square wave reference)."""
    return simulate(estimation_reference(), seed=seed, name="robot_arm_estimation", **kwargs)


def simulate_validation(seed: int = 1, **kwargs: Any) -> Simulation:
    """The validation experiment (0.1/0.3/0.5 Hz multisine reference)."""
    return simulate(validation_reference(), seed=seed, name="robot_arm_validation", **kwargs)
