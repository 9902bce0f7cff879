"""The one interface every online estimator implements (KF, SSKF, EKF, UKF, PF, ARMAX+TVKF).

Time convention (one prediction period per step, k = 0, 1, ...)::

    state held by the estimator:  x(k|j), P(k|j)   (j = k-1 after a correction, j < k-1 between)
    output(u)        -> y(k|j) = h(x(k|j), u(k))          the prediction published for step k
    correct(y, u)    -> innovation e = y(k) - y(k|j), x(k|k), P(k|k)   (NaN entries of y skipped)
    predict(u)       -> x(k+1|k) from x(k|k) (or x(k|j)) with u(k) held over the period
    forecast(u, H)   -> y(k+1..k+H | now) without changing the estimator

A step is ``output -> [correct] -> predict``; :meth:`Estimator.step` does exactly that and
returns a :class:`StepResult`. Multi-rate operation (correct on every N-th step only) is
:func:`kf_estimator.estimators.multirate.run` / the node scheduler calling ``step`` with
``y=None`` between corrections, so the published prediction between corrections is the
N-step-ahead one.

Units are those of the model's signals; time is in seconds.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..errors import KfEstimatorError
from ..linalg import readonly_view


class EstimatorConfigError(KfEstimatorError):
    """An estimator option, argument or model it cannot run on; the message names the key, what
    was expected and what was found."""


@dataclass
class StepResult:
    """What one estimator step produced (shapes: n states, p outputs).

    y_pred      (p,)   predicted output y(k|j) before the correction
    innovation  (p,)   y(k) - y(k|j); NaN for entries not measured / not corrected
    S           (p, p) innovation covariance of y(k|j)
    nis         float  normalised innovation squared e' S^-1 e over the measured entries (NaN if none)
    n_measured  int    number of entries used in the correction (degrees of freedom of nis)
    y_corr      (p,)   corrected output h(x(k|k), u(k)) (= y_pred when not corrected)
    x           (n,)   state after the correction x(k|k) (= x(k|j) when not corrected)
    P           (n, n) its covariance
    corrected   bool   whether a correction happened at this step
    """

    y_pred: np.ndarray
    innovation: np.ndarray
    S: np.ndarray
    nis: float
    n_measured: int
    y_corr: np.ndarray
    x: np.ndarray
    P: np.ndarray
    corrected: bool


class CovarianceSource(Protocol):
    """Where a :class:`DeferredCovarianceResult` reads its ``P`` (n, n) from, once."""

    @property
    def P(self) -> np.ndarray: ...


class DeferredCovarianceResult(StepResult):
    """A :class:`StepResult` whose ``P`` (n, n) is read from ``source.P`` on first access.

    For estimators whose covariance is not part of their recursion (the particle filter: the
    weighted cloud covariance is about a fifth of its step, and the nodes never read it). Read,
    assigned, copied and pickled like a StepResult.
    """

    def __init__(self, source: CovarianceSource, **fields: object) -> None:
        self._source = source
        super().__init__(P=None, **fields)   # the dataclass __init__ assigns through the setter below

    @property
    def P(self) -> np.ndarray:  # type: ignore[override]
        if self._P is None:
            self._P = self._source.P
            self._source = None
        return self._P

    @P.setter
    def P(self, value: np.ndarray | None) -> None:
        self._P = value


@dataclass
class HealthCounters:
    """Counts of bad data an estimator met and handled (it never raises on data)."""

    nonfinite_measurements: int = 0   # measurement entries that were NaN/Inf and skipped
    nonfinite_inputs: int = 0         # input entries that were NaN/Inf (last good value held)
    resets: int = 0                   # resets (user request or divergence guard)
    gated: int = 0                    # measurement entries rejected by Mahalanobis gating
    extra: dict[str, int] = field(default_factory=dict)



class Estimator(ABC):
    """Common interface of the online estimators (see module docstring)."""

    #: number of states, inputs, outputs
    n: int
    m: int
    p: int
    #: prediction period in seconds
    Ts: float

    def __init__(self) -> None:
        self.health = HealthCounters()
        self._u_last: np.ndarray | None = None

    # -- to implement ------------------------------------------------------------------
    @abstractmethod
    def reset(self, x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        """Back to the initial state (the model's x0/P0 unless given)."""

    @abstractmethod
    def output(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(y(k|j) (p,), its covariance S (p, p)) for the held input ``u`` (m,)."""

    @abstractmethod
    def correct(self, y: np.ndarray, u: np.ndarray) -> StepResult:
        """Correct with measurement ``y`` (p,) (NaN = not measured) at input ``u`` (m,)."""

    @abstractmethod
    def predict(self, u: np.ndarray) -> None:
        """Advance one prediction period with ``u`` (m,) held: x(k+1|k)."""

    @abstractmethod
    def forecast(self, u: np.ndarray, horizon: int) -> np.ndarray:
        """Outputs y(k+1..k+horizon | now) (horizon, p) with ``u`` (m,) or (horizon, m) held/given.

        Does not change the estimator.
        """

    # Gaussian filters keep their state in ``_x`` (n,) and ``_P`` (n, n); others (the particle
    # filter's moments) override these two properties.
    @property
    def x(self) -> np.ndarray:
        """Current state estimate (n,), a read-only view (the filters keep values derived from it
        between steps: copy it to work on it; start from another state with ``reset``)."""
        return readonly_view(self._x)

    @property
    def P(self) -> np.ndarray:
        """Current state covariance (n, n), a read-only view (as :attr:`x`)."""
        return readonly_view(self._P)

    # -- shared ------------------------------------------------------------------------
    def reset_diverged(self) -> None:
        """Reset after a divergence (non-finite state, or the NIS guard), counted in ``health.resets``."""
        self.health.resets += 1
        self.reset()

    def _accept_prediction(self, x_next: np.ndarray, P_next: np.ndarray) -> None:
        """Take x(k+1|k), P(k+1|k) as the new state, or :meth:`reset_diverged` when not finite.

        One sum per array: NaN and Inf propagate into it (a finite sum overflows only past 1e308,
        a state that is diverged anyway).
        """
        if math.isfinite(float(x_next.sum()) + float(P_next.sum())):
            self._x, self._P = x_next, P_next
        else:
            self.reset_diverged()

    def clean_input(self, u: np.ndarray | None) -> np.ndarray:
        """``u`` (m,) with non-finite entries replaced by the last good value (counted)."""
        if u is None:
            u = np.zeros(self.m) if self._u_last is None else self._u_last
        if type(u) is not np.ndarray or u.dtype != np.float64 or u.shape != (self.m,):
            u = np.asarray(u, dtype=float).reshape(self.m)
        if math.isfinite(sum(u.tolist())):  # fast path: all entries finite (the sum overflows only past 1e308)
            self._u_last = u
            return u
        bad = ~np.isfinite(u)
        if bad.any():
            self.health.nonfinite_inputs += int(bad.sum())
            held = np.zeros(self.m) if self._u_last is None else self._u_last
            u = np.where(bad, held, u)
        self._u_last = u
        return u

    def _uncorrected_result(self, y_pred: np.ndarray, S: np.ndarray) -> StepResult:
        """The result of a step without a correction: y(k|j) (p,), its S (p, p), copies of the held x, P."""
        return StepResult(y_pred=y_pred, innovation=np.full(self.p, np.nan), S=S, nis=float("nan"),
                          n_measured=0, y_corr=y_pred, x=self.x.copy(), P=self.P.copy(), corrected=False)

    def step(self, u: np.ndarray | None, y: np.ndarray | None) -> StepResult:
        """One full step: predicted output, correction if ``y`` is given, prediction.

        Returns the result of step k (before the time update to k+1).
        """
        u = self.clean_input(u)
        if y is None:
            result = self._uncorrected_result(*self.output(u))
        else:
            result = self.correct(np.asarray(y, dtype=float).reshape(self.p), u)
        self.predict(u)
        return result
