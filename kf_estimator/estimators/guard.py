"""Divergence guard on the normalised innovation squared (NIS) of any :class:`Estimator`.

A consistent filter's NIS over the last ``window`` corrections sums to a chi-square variable
with D = sum of their measured entries degrees of freedom. The guard declares divergence when
that sum is FAR outside its band: above both ``chi2.isf(false_alarm, D)`` (default 1e-9: about
one false alarm per 10^9 windows on a correct model) and ``factor * D`` (default 100: a mean NIS
a hundred times its expected value of 1, so the transient after a reset or a mis-tuned
filter - reported, not reset, by the node's NIS band - does not trigger it): a state that is
finite but far off (e.g. after a huge input) and no longer pulled back by the measurements. :func:`guarded_step` then resets the
estimator and counts it in ``health.resets`` and ``health.extra["nis_resets"]``. (A
non-finite state is each estimator's own guard; this one covers the finite divergence.)

The first ``warmup`` corrections after a start or reset (default: one window) are not judged:
a filter started from a prior inconsistent with the data (x0 = 0 on a system in motion: NIS in
the thousands for a few dozen steps, measured on the recursive ARMAX filter on the robot-arm
validation bag) is converging, not diverging, and resetting it would only restart that transient.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np
from scipy.stats import chi2

from .base import Estimator, StepResult


class NISGuard:
    """Sliding sum of the last ``window`` NIS values and its chi-square alarm threshold."""

    def __init__(self, window: int = 50, false_alarm: float = 1e-9, factor: float = 100.0,
                 warmup: int | None = None) -> None:
        if window < 1:
            raise ValueError(f"NIS guard window: expected an integer >= 1, found {window}")
        if not 0.0 < false_alarm < 1.0:
            raise ValueError(f"NIS guard false_alarm: expected a probability in (0, 1), found {false_alarm}")
        self.window = int(window)
        self.false_alarm = float(false_alarm)
        self.factor = float(factor)
        self.warmup = self.window if warmup is None else int(warmup)
        self._seen = 0
        self._values: deque[tuple[float, int]] = deque(maxlen=self.window)
        self._thresholds: dict[int, float] = {}

    def clear(self) -> None:
        """Forget the window (after a reset); the warm-up starts again."""
        self._values.clear()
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
        self._seen += 1
        if self._seen <= self.warmup:
            return False
        self._values.append((nis if math.isfinite(nis) else math.inf, int(dof)))
        if len(self._values) < self.window:
            return False
        total = sum(v for v, _ in self._values)
        return total > self.threshold(sum(d for _, d in self._values))


def guarded_step(estimator: Estimator, guard: NISGuard, u: np.ndarray | None, y: np.ndarray | None) -> StepResult:
    """``estimator.step(u, y)``; on divergence (see :class:`NISGuard`) reset it and count it.

    The returned result is the step's own (the reset takes effect from the next step).
    """
    result = estimator.step(u, y)
    if result.corrected and guard.update(result.nis, result.n_measured):
        estimator.reset_diverged()
        guard.clear()
        estimator.health.extra["nis_resets"] = estimator.health.extra.get("nis_resets", 0) + 1
    return result
