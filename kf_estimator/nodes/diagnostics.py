"""Accounting and health figures of an estimator node (no rclpy).

Every received message ends in exactly one bucket::

    received == processed + late + sum(rejected.values()) + buffered

``rejected`` is keyed by reason: ``non_finite`` (every channel value of the message NaN/Inf),
``missing_field`` (a field absent or a sequence too short), ``bad_stamp`` (zero stamp),
``bad_length`` (a sensor_msgs/JointState whose non-empty name/position/velocity/effort
arrays differ in length).
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

REJECT_REASONS = ("non_finite", "missing_field", "bad_stamp", "bad_length")
_monotonic = time.monotonic


@dataclass
class Counters:
    """Message and event counts (see module docstring)."""

    received: int = 0
    processed: int = 0
    late: int = 0
    rejected: dict[str, int] = field(default_factory=lambda: {r: 0 for r in REJECT_REASONS})
    non_finite_values: int = 0     # single channel values that were NaN/Inf (message still used)
    superseded: int = 0            # measurements replaced by a newer one on the same step
    unused_measurements: int = 0   # measurements on steps where no correction was due
    time_jumps: int = 0
    resets: int = 0                # estimator resets (time jumps + ~/reset calls)
    steps: int = 0
    corrections: int = 0
    incompatible_qos: int = 0      # requested-incompatible-QoS events of the subscriptions
    callback_errors: int = 0       # unexpected exceptions caught in a callback (a bug: please report)
    publish_errors: int = 0        # output messages the middleware refused (e.g. a full keep-all history)

    def reject(self, reason: str) -> None:
        """Count one rejected message."""
        self.rejected[reason] += 1

    @property
    def rejected_total(self) -> int:
        """All rejected messages."""
        return sum(self.rejected.values())


class StepTimer:
    """Compute time per step on the steady clock (``time.perf_counter_ns``), last ``size`` steps."""

    def __init__(self, size: int = 1000) -> None:
        self.samples: deque[float] = deque(maxlen=size)

    def add(self, ns: int) -> None:
        """One step that took ``ns`` nanoseconds (measured with ``time.perf_counter_ns``)."""
        self.samples.append(ns / 1e3)

    def summary(self) -> tuple[float, float]:
        """(mean, max) compute time per step in microseconds (NaN if none)."""
        if not self.samples:
            return float("nan"), float("nan")
        return float(np.mean(self.samples)), float(np.max(self.samples))


class RateMeter:
    """Steps per second of steady-clock time over a sliding window of ``window`` seconds."""

    def __init__(self, window: float = 5.0) -> None:
        self.window = window
        self.times: deque[float] = deque()

    def tick(self) -> None:
        """One step done now."""
        now = _monotonic()
        times, window = self.times, self.window
        times.append(now)
        while now - times[0] > window:   # never empties: the newest is now
            times.popleft()

    def rate(self) -> float:
        """Achieved steps per second (0 if fewer than two steps in the window)."""
        now = time.monotonic()
        while self.times and now - self.times[0] > self.window:
            self.times.popleft()
        if len(self.times) < 2:
            return 0.0
        return (len(self.times) - 1) / max(self.times[-1] - self.times[0], 1e-9)


class NISWindow:
    """Mean NIS over the last ``size`` corrections and its two-sided chi-square band.

    For M corrections with d_i measured entries, sum(NIS) ~ chi2(sum d_i) when the filter is
    consistent, so the band of the mean is chi2.ppf([a/2, 1 - a/2], sum d) / M. The default
    a = 0.001 (a 99.9 % band): with 95 % a consistent filter warned on 5.7 % of its statuses in a
    600 s soak (bench/soak.py), a false alarm every twenty seconds.
    """

    def __init__(self, size: int = 500, alpha: float = 0.001) -> None:
        self.values: deque[tuple[float, int]] = deque(maxlen=size)
        self.alpha = alpha

    def add(self, nis: float, dof: int) -> None:
        """One correction's NIS with ``dof`` measured entries."""
        if dof > 0 and math.isfinite(nis):
            self.values.append((nis, dof))

    def summary(self) -> tuple[float, float, float, int]:
        """(mean NIS, band low, band high, number of corrections); NaNs when empty."""
        if not self.values:
            return float("nan"), float("nan"), float("nan"), 0
        m = len(self.values)
        total = sum(v for v, _ in self.values)
        dof = sum(d for _, d in self.values)
        low, high = chi2.ppf([self.alpha / 2, 1 - self.alpha / 2], dof) / m
        return total / m, float(low), float(high), m

    def clear(self) -> None:
        """Forget all values."""
        self.values.clear()
