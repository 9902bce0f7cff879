"""Seed 001: closed-loop lateral UAV dynamics, position set point -> (position, acceleration).

    Gp(z) = rho5 / D(z)      Ga(z) = (rho6 z^2 + rho7 z + rho8) / D(z)
    D(z)  = z^4 + rho1 z^3 + rho2 z^2 + rho3 z + rho4,     Ts = 0.01 s (100 Hz)

Realised as the seed prints it (controller canonical with state scaling (8, 4, 4, 8)).

Noise: output error, K = 0, weighted by the measured measurement-noise covariance
V = diag(1.83e-7 m^2, 6.83e-3 (m/s^2)^2). This is the seed's own structure (``greyest`` on
``ss(tf(...))``, no disturbance model) and keeps the identified G the plant the seed's Kalman
filter later runs with its own V and W = B Q B'. The two outputs' noise levels differ by
4e4, so the prediction errors must be weighted by V^-1/2: unweighted, the acceleration noise
swamps the position fit and the parameter std is meaningless.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ...data.dataset import IOData
from ...model.statespace import Signal
from ..grey_structure import GreyStructure
from . import shared_tf

TS = 0.01
NAMES = [f"rho{i}" for i in range(1, 9)]
#: the seed's printed estimates and their std (rho4 as printed, i.e. rounded)
SEED_RHO = np.array([-3.8599, 5.5895, -3.5991, 0.8695, 1.332e-6, -1.397e-2, 2.786e-2, -1.389e-2])
SEED_STD = np.array([0.0016, 0.0048, 0.0047, 0.0015, 0.014e-6, 0.0160e-2, 0.0320e-2, 0.016e-2])
V = np.diag([1.83e-7, 6.83e-3])
SCALING = (8.0, 4.0, 4.0, 8.0)
NUM_ORDERS = (0, 2)


def seed_truth() -> np.ndarray:
    """The printed rho with rho4 adjusted (within its std) so that Gp(1) = 1: 1 + rho1..rho4 = rho5."""
    rho = SEED_RHO.copy()
    rho[3] = rho[4] - (1.0 + rho[0] + rho[1] + rho[2])
    return rho


def structure(initial: Sequence[float] | str | None = None, data: IOData | Sequence[IOData] | None = None,
              output_covariance: np.ndarray | None = None) -> GreyStructure:
    """The uav_lateral grey structure.

    initial: rho1..rho8, or "seed" (the printed values, DC-adjusted), or None: least-squares
    prefit on ``data`` when given, else 1e-6 (the seed's start). output_covariance defaults to V.
    """
    Lam = V if output_covariance is None else np.atleast_2d(np.asarray(output_covariance, dtype=float))
    init = seed_truth() if isinstance(initial, str) and initial == "seed" else initial
    return shared_tf.structure(
        4, NUM_ORDERS, TS, initial=init, data=data, output_covariance=Lam, names=NAMES, scaling=SCALING,
        inputs=[Signal("position_setpoint", "m")],
        outputs=[Signal("position", "m"), Signal("acceleration", "m/s^2")], name="uav_lateral",
    )
