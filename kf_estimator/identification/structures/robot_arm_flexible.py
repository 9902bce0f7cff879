"""Seed 000: linearised three-mass flexible robot arm, motor torque -> motor angular velocity.

States x1 = qm - qg, x2 = qg - qa (rad), x3 = dqm/dt, x4 = dqg/dt, x5 = dqa/dt (rad/s)::

    dx1 = x3 - x4                      dx2 = x4 - x5
    dx3 = -k31 x1 - k33 x3 + k34 x4 + b u
    dx4 = k41 x1 - k42 x2 + k43 x3 - k44 x4 + k45 x5
    dx5 = k52 x2 + k5 (x4 - x5)        y = x3

Continuous time. Process noise w with Rw = diag(r1..r5) on every state, measurement noise
Ry = 1; K is the stationary Kalman gain (CARE), K = 0 when all r ~ 0 (MATLAB's
``robotARMLinearODE``). All 16 parameters >= 0; initial state fixed to zero. Initial guesses
from the physical parameters exactly as the seed computes them.
"""
from __future__ import annotations

import numpy as np

from ...model.statespace import Parameter, Signal
from ..grey_structure import GreyStructure

#: the seed's physical parameters (SI units)
PHYSICAL = {"Fv": 0.00986347, "J": 0.032917, "a_m": 0.17911, "a_g": 0.612062, "k_g": 20.5927,
            "d_g": 0.0624181, "k_a": 20.2307, "d_a": 0.00987528}
K_NAMES = ["k31", "k33", "k34", "b", "k41", "k42", "k43", "k44", "k45", "k52", "k5"]
R_NAMES = [f"r{i}" for i in range(1, 6)]


def initial_guess(Fv: float, J: float, a_m: float, a_g: float, k_g: float, d_g: float,
                  k_a: float, d_a: float) -> dict[str, float]:
    """k31 .. k5 from the physical parameters (the seed's formulas)."""
    b = 1 / J / a_m
    g = 1 / J / a_g
    a = 1 / J / (1 - a_m - a_g)
    return {"k31": b * k_g, "k33": b * (d_g + Fv), "k34": b * d_g, "b": b,
            "k41": g * k_g, "k42": g * k_a, "k43": g * d_g, "k44": g * (d_g + d_a), "k45": g * d_a,
            "k52": k_a * a, "k5": d_a * a}


def matrices(par: dict[str, float]) -> tuple[np.ndarray, ...]:
    """(A, B, C, D, Rw, Ry) at the named parameters."""
    p = par
    A = np.array([[0, 0, 1, -1, 0],
                  [0, 0, 0, 1, -1],
                  [-p["k31"], 0, -p["k33"], p["k34"], 0],
                  [p["k41"], -p["k42"], p["k43"], -p["k44"], p["k45"]],
                  [0, p["k52"], 0, p["k5"], -p["k5"]]], dtype=float)
    B = np.array([[0], [0], [p["b"]], [0], [0]], dtype=float)
    C = np.array([[0, 0, 1, 0, 0]], dtype=float)
    D = np.zeros((1, 1))
    Rw = np.diag([p[n] for n in R_NAMES])
    return A, B, C, D, Rw, np.eye(1)


def structure(initial: dict[str, float] | None = None, estimate_noise: bool = True) -> GreyStructure:
    """The robot_arm_flexible grey structure (continuous).

    initial: overrides of any parameter's initial value; estimate_noise False fixes r = 0 (K = 0).
    """
    values = {**initial_guess(**PHYSICAL), **{n: 0.0 for n in R_NAMES}, **(initial or {})}
    params = [Parameter(n, float(values[n]), min=0.0) for n in K_NAMES]
    params += [Parameter(n, float(values[n]), min=0.0, fixed=not estimate_noise) for n in R_NAMES]
    return GreyStructure(
        name="robot_arm_flexible", parameters=params, matrices=matrices, domain="continuous",
        x0=np.zeros(5), inputs=[Signal("torque", "N m")], outputs=[Signal("motor_speed", "rad/s")],
        description="seed 000 linearised flexible robot arm, Rw = diag(r), Ry = 1",
    )
