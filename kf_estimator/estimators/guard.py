"""Divergence guard on the normalised innovation squared (NIS) of any :class:`Estimator`.

A consistent filter's NIS over the last ``window`` corrections sums to a chi-square variable
with D = sum of their measured entries degrees of freedom. The guard declares divergence when
that sum is FAR outside its band: above both ``chi2.isf(false_alarm, D)`` (default 1e-9: about
one false alarm per 10^9 windows on a correct model) and ``factor * D`` (default 100: a mean NIS
a hundred times its expected value of 1, so the transient after a reset or a mis-tuned
filter - reported, not reset, by the node's NIS band - does not trigger it): a state that is
finite but far off (e.g. after a huge input) and no longer pulled back by the measurements.
:func:`guarded_step` then resets the
estimator and counts it in ``health.resets`` and ``health.extra["nis_resets"]``. (A
non-finite state is each estimator's own guard; this one covers the finite divergence.)

Optional measurement gating (:class:`MahalanobisGate`): before a correction, each measured entry
whose squared Mahalanobis distance (y_i - y_pred_i)^2 / S_ii exceeds a threshold is skipped
(treated as not measured) and counted in ``health.gated``; an estimator whose every measured
entry was gated for ``max_consecutive`` corrections in a row has lost its measurements (it would
never accept one again) and is reset like a divergence (``health.extra["gate_resets"]``).

The first ``warmup`` corrections after a start or reset (default: one window) are not judged:
a filter started from a prior inconsistent with the data (x0 = 0 on a system in motion gives a
NIS in the thousands for dozens of steps) is converging, not diverging, and resetting it would
only restart that transient.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np
from scipy.stats import chi2

from .base import Estimator, EstimatorConfigError, StepResult


class NISGuard:
    """Sliding sum of the last ``window`` NIS values and its chi-square alarm threshold."""

    def __init__(self, window: int = 50, false_alarm: float = 1e-9, factor: float = 100.0,
                 warmup: int | None = None) -> None:
        if window < 1:
            raise EstimatorConfigError(f"NIS guard window: expected an integer >= 1, found {window}")
        if not 0.0 < false_alarm < 1.0:
            raise EstimatorConfigError(f"NIS guard false_alarm: expected a probability in (0, 1), found {false_alarm}")
        self.window = int(window)
        self.false_alarm = float(false_alarm)
        self.factor = float(factor)
        self.warmup = self.window if warmup is None else int(warmup)
        self._seen = 0
        self._values: deque[tuple[float, int, bool]] = deque()   # (NIS or 0, dof, finite)
        self._sum = 0.0        # running sum of the finite NIS values in the window
        self._infinite = 0     # non-finite ones (counted apart: inf - inf would poison the sum)
        self._dof = 0
        self._thresholds: dict[int, float] = {}

    def clear(self) -> None:
        """Forget the window (after a reset); the warm-up starts again."""
        self._values.clear()
        self._sum, self._infinite, self._dof = 0.0, 0, 0
        self._seen = 0

    def threshold(self, dof: int) -> float:
        """Alarm threshold of the NIS sum with ``dof`` degrees of freedom."""
        t = self._thresholds.get(dof)
        if t is None:
            t = self._thresholds[dof] = max(float(chi2.isf(self.false_alarm, dof)), self.factor * dof)
        return t

    def update(self, nis: float, dof: int) -> bool:
        """Add one correction; True when the full window's NIS sum is beyond the threshold.

        A non-finite NIS (an overflowing innovation) counts as beyond it.
        """
        if dof <= 0:
            return False
        seen = self._seen = self._seen + 1
        if seen <= self.warmup:
            return False
        finite = math.isfinite(nis)
        value = nis if finite else 0.0
        values = self._values
        values.append((value, dof, finite))
        total = self._sum + value
        self._infinite += not finite
        dofs = self._dof + dof
        n, window = len(values), self.window
        if n > window:
            old, old_dof, old_finite = values.popleft()
            total -= old
            dofs -= old_dof
            self._infinite -= not old_finite
            n -= 1
            if seen % window == 0:  # re-sum now and then: a huge value leaving cancels digits
                total = math.fsum(v for v, _, _ in values)
        self._sum, self._dof = total, dofs
        if n < window:
            return False
        if self._infinite > 0:
            return True
        t = self._thresholds.get(dofs)
        return total > (t if t is not None else self.threshold(dofs))


class MahalanobisGate:
    """Per-entry measurement gate on the squared Mahalanobis distance d2_i = e_i^2 / S_ii.

    ``threshold``: d2 above which an entry is skipped; d2 of a consistent filter is chi-square
    with 1 degree of freedom, so 25 (5 sigma) wrongly gates 5.7e-7 of the good entries and
    :meth:`false_rejection` gives the rate of any threshold. ``max_consecutive``: corrections in a
    row with every measured entry gated after which the estimator is declared lost (see module
    docstring).
    """

    def __init__(self, threshold: float = 25.0, max_consecutive: int = 50) -> None:
        if not (isinstance(threshold, (int, float)) and math.isfinite(threshold) and threshold > 0):
            raise EstimatorConfigError(f"Mahalanobis gate threshold: expected a finite number > 0 (squared sigmas), "
                             f"found {threshold!r}")
        if max_consecutive < 1:
            raise EstimatorConfigError(
                f"Mahalanobis gate max_consecutive: expected an integer >= 1, found {max_consecutive!r}")
        self.threshold = float(threshold)
        self.max_consecutive = int(max_consecutive)
        self._streak = 0

    def false_rejection(self) -> float:
        """Probability that one entry of a consistent filter is gated (chi-square, 1 dof)."""
        return float(chi2.sf(self.threshold, 1))

    def clear(self) -> None:
        """Forget the streak of fully gated corrections (after a reset)."""
        self._streak = 0

    def apply(self, estimator: Estimator, u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, int, bool]:
        """(``y`` (p,) with the gated entries set to NaN, how many were gated, lost) for the clean
        input ``u`` (m,).

        ``lost``: every measured entry would be gated for the (``max_consecutive`` + 1)-th correction in a row.
        """
        y = np.asarray(y, dtype=float).reshape(estimator.p)
        measured = np.isfinite(y)
        if not measured.any():
            return y, 0, False
        y_pred, S = estimator.output(u)
        with np.errstate(divide="ignore", invalid="ignore"):
            d2 = (y - y_pred) ** 2 / np.diagonal(S)
        gated = measured & (d2 > self.threshold)
        n_gated = int(gated.sum())
        if not n_gated:
            self._streak = 0
            return y, 0, False
        self._streak = self._streak + 1 if n_gated == measured.sum() else 0
        return np.where(gated, np.nan, y), n_gated, self._streak > self.max_consecutive


def _count(estimator: Estimator, key: str) -> None:
    estimator.health.extra[key] = estimator.health.extra.get(key, 0) + 1


def guarded_step(estimator: Estimator, guard: NISGuard, u: np.ndarray | None, y: np.ndarray | None,
                 gate: MahalanobisGate | None = None) -> StepResult:
    """``estimator.step(u, y)``; on divergence (see :class:`NISGuard`) reset it and count it.

    With a ``gate``, the entries of ``y`` it rejects are skipped in the correction; when it
    declares the estimator lost, the estimator is reset first and this step corrects with all of
    ``y``. The returned result is the step's own (a NIS reset takes effect from the next step).
    """
    n_gated = 0
    if gate is not None and y is not None:
        u = estimator.clean_input(u)
        y_gated, n_gated, lost = gate.apply(estimator, u, y)
        if lost:
            n_gated = 0
            estimator.reset_diverged()
            guard.clear()
            gate.clear()
            _count(estimator, "gate_resets")
        else:
            y = y_gated
            estimator.health.gated += n_gated
    result = estimator.step(u, y)
    if n_gated:
        estimator.health.nonfinite_measurements -= n_gated  # gated entries reach the filter as NaN: not bad data
    if result.corrected and guard.update(result.nis, result.n_measured):
        estimator.reset_diverged()
        guard.clear()
        if gate is not None:
            gate.clear()
        _count(estimator, "nis_resets")
    return result
