"""Steady-state Kalman design from the algebraic Riccati equation, correlated noise included.

Discrete system ``x+ = A x + B u + G w``, ``y = C x + D u + v``, E[ww'] = Q (g, g),
E[vv'] = R (p, p), E[wv'] = N (g, p). The steady prior covariance P = P(k|k-1) solves the DARE
(``control.dare`` on the dual pair)::

    P = A P A' + G Q G' - (A P C' + G N) S^-1 (A P C' + G N)',    S = C P C' + R

and the design holds

* predictor gain ``Kp = (A P C' + G N) S^-1`` (n, p): x(k+1|k) = A x(k|k-1) + B u + Kp e.
  This is what ``control.dlqe`` returns as "L" (python-control issue 1173), *not* the filter gain;
* filter gain ``M = P C' S^-1`` (n, p): x(k|k) = x(k|k-1) + M e;
* noise gain ``Mw = N S^-1`` (g, p): w(k|k) = Mw e, so ``Kp = A M + G Mw``;
* the filtered covariance ``P_filt = P - M S M'``.

For a continuous system (:func:`care_design`) the CARE gives ``L = (P C' + G N) R^-1``
(``control.lqe``). Rank checks: observability of (A, C) and reachability of (A, G Q^1/2) are
reported as numbers (ranks out of n), together with the predictor's closed-loop poles.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import control
import numpy as np

from ..linalg import psd_sqrt, robust_sqrt, sym
from ..model.statespace import StateSpaceModel
from .base import EstimatorConfigError

if TYPE_CHECKING:   # common builds on this module's DARE design; the type is only annotated here
    from .common import DiscreteSystem

__all__ = ["SteadyStateDesign", "care_design", "dare_design", "model_design", "psd_sqrt", "rank_checks",
           "robust_sqrt", "system_design"]


@dataclass(frozen=True)
class SteadyStateDesign:
    """Result of a steady-state design (shapes: n states, p outputs, g noise inputs).

    P (n, n) prior covariance; S (p, p) innovation covariance (discrete) or R (continuous);
    predictor_gain (n, p); filter_gain (n, p) and noise_gain (g, p) (discrete only, else None);
    P_filtered (n, n) (discrete only); closed_loop_poles (n,) of A - Kp C;
    observability_rank and reachability_rank out of n.
    """

    domain: str
    P: np.ndarray
    S: np.ndarray
    predictor_gain: np.ndarray
    filter_gain: np.ndarray | None
    noise_gain: np.ndarray | None
    P_filtered: np.ndarray | None
    closed_loop_poles: np.ndarray
    observability_rank: int
    reachability_rank: int
    n: int

    @property
    def observable(self) -> bool:
        return self.observability_rank == self.n

    @property
    def reachable(self) -> bool:
        return self.reachability_rank == self.n


def rank_checks(A: np.ndarray, C: np.ndarray, G: np.ndarray, Q: np.ndarray) -> tuple[int, int]:
    """(rank of obsv(A, C), rank of ctrb(A, G Q^1/2)), each out of n."""
    obs = int(np.linalg.matrix_rank(control.obsv(A, C)))
    reach = int(np.linalg.matrix_rank(control.ctrb(A, G @ psd_sqrt(Q))))
    return obs, reach


def dare_design(A: np.ndarray, C: np.ndarray, G: np.ndarray, Q: np.ndarray, R: np.ndarray,
                N: np.ndarray | None = None) -> SteadyStateDesign:
    """Discrete steady-state design (see module docstring). Raises ValueError when the DARE has no
    stabilising solution (the message gives the observability / reachability ranks)."""
    n, p = A.shape[0], C.shape[0]
    N = np.zeros((G.shape[1], p)) if N is None else N
    obs, reach = rank_checks(A, C, G, Q)
    try:
        P, _, _ = control.dare(A.T, C.T, sym(G @ Q @ G.T), sym(R), S=G @ N)
    except Exception as exc:  # noqa: BLE001  (python-control raises ControlArgument, ValueError, LinAlgError)
        raise EstimatorConfigError(
            f"steady-state design failed: the DARE has no stabilising solution ({exc}); "
            f"observability rank {obs}/{n}, reachability rank of (A, G Q^1/2) {reach}/{n}"
        ) from None
    P = sym(np.asarray(P))
    S = sym(C @ P @ C.T + R)
    Kp = np.linalg.solve(S, (A @ P @ C.T + G @ N).T).T
    M = np.linalg.solve(S, (P @ C.T).T).T
    Mw = np.linalg.solve(S, N.T).T
    P_filt = sym(P - M @ S @ M.T)
    return SteadyStateDesign(
        domain="discrete", P=P, S=S, predictor_gain=Kp, filter_gain=M, noise_gain=Mw,
        P_filtered=P_filt, closed_loop_poles=np.linalg.eigvals(A - Kp @ C),
        observability_rank=obs, reachability_rank=reach, n=n,
    )


def care_design(A: np.ndarray, C: np.ndarray, G: np.ndarray, Q: np.ndarray, R: np.ndarray,
                N: np.ndarray | None = None) -> SteadyStateDesign:
    """Continuous steady-state design: P from the CARE, ``L = (P C' + G N) R^-1`` (control.lqe's gain)."""
    n, p = A.shape[0], C.shape[0]
    N = np.zeros((G.shape[1], p)) if N is None else N
    obs, reach = rank_checks(A, C, G, Q)
    try:
        P, _, _ = control.care(A.T, C.T, sym(G @ Q @ G.T), sym(R), S=G @ N)
    except Exception as exc:  # noqa: BLE001  (see dare_design)
        raise EstimatorConfigError(
            f"steady-state design failed: the CARE has no stabilising solution ({exc}); "
            f"observability rank {obs}/{n}, reachability rank of (A, G Q^1/2) {reach}/{n}"
        ) from None
    P = sym(np.asarray(P))
    L = np.linalg.solve(R, (P @ C.T + G @ N).T).T
    return SteadyStateDesign(
        domain="continuous", P=P, S=sym(np.asarray(R, dtype=float)), predictor_gain=L, filter_gain=None,
        noise_gain=None, P_filtered=None, closed_loop_poles=np.linalg.eigvals(A - L @ C),
        observability_rank=obs, reachability_rank=reach, n=n,
    )


def system_design(system: DiscreteSystem) -> SteadyStateDesign:
    """:func:`dare_design` of an estimator's :class:`~kf_estimator.estimators.common.DiscreteSystem`."""
    return dare_design(system.A, system.C, system.G, system.Q, system.R, system.N)


def model_design(model: StateSpaceModel) -> SteadyStateDesign:
    """Steady-state design of a model in its own domain (DARE if discrete, CARE if continuous)."""
    noise = model.noise()
    design = dare_design if model.is_discrete else care_design
    return design(model.A, model.C, noise.G, noise.Q, noise.R, noise.N)
