"""The executor that spins the nodes and tools: rclpy's C++ EventsExecutor when available.

``KF_ESTIMATOR_EXECUTOR`` (environment) chooses:

    ``auto`` (default)   ``rclpy.experimental.EventsExecutor`` when it imports and starts,
                         else ``rclpy.executors.SingleThreadedExecutor`` (Humble / Jazzy lack it);
                         the SingleThreadedExecutor for work driven by timers (``timers=True``,
                         e.g. ``mode: timer``), see below
    ``events``           the EventsExecutor; an error when this rclpy has none
    ``single_threaded``  the SingleThreadedExecutor

Both run every callback (subscriptions, timers, services, QoS events) in the thread that
calls ``spin_once``; the EventsExecutor dispatches from an event queue in C++ instead of
rebuilding a wait set in Python on every spin, which is most of rclpy's per-message cost.
Two differences: while messages keep arriving faster than they are handled, it runs timers
rarely (so work driven by timers takes the SingleThreadedExecutor), and it takes a backlog one
subscription at a time (all queued messages of one topic, then the next), where the
SingleThreadedExecutor alternates between topics.
"""
from __future__ import annotations

import os
from typing import Any

from ..errors import KfEstimatorError

ENV = "KF_ESTIMATOR_EXECUTOR"
CHOICES = ("auto", "events", "single_threaded")


class ExecutorChoiceError(KfEstimatorError):
    """``KF_ESTIMATOR_EXECUTOR`` names no executor, or one this rclpy does not have."""


def requested() -> str:
    """The executor asked for in ``KF_ESTIMATOR_EXECUTOR`` (default ``auto``)."""
    value = os.environ.get(ENV, "").strip().lower() or "auto"
    if value not in CHOICES:
        raise ExecutorChoiceError(f"environment variable {ENV}: expected one of {', '.join(CHOICES)}, "
                                  f"found {os.environ[ENV]!r}")
    return value


def events_executor_class() -> Any | None:
    """rclpy's EventsExecutor factory, or None when this rclpy has none."""
    try:
        from rclpy.experimental import EventsExecutor
    except (ImportError, AttributeError):
        return None
    return EventsExecutor


def make_executor(context: Any = None, choice: str | None = None, timers: bool = False) -> tuple[Any, str]:
    """(executor on ``context`` (None: the default context), its kind: ``events`` or
    ``single_threaded``) for ``choice`` (None: :func:`requested`); ``timers``: the caller's work
    runs in timers, so ``auto`` takes the SingleThreadedExecutor (module docstring)."""
    from rclpy.executors import SingleThreadedExecutor

    choice = requested() if choice is None else choice
    if choice not in CHOICES:
        raise ExecutorChoiceError(f"executor: expected one of {', '.join(CHOICES)}, found {choice!r}")
    if choice == "events" or (choice == "auto" and not timers):
        factory = events_executor_class()
        if factory is not None:
            try:
                return factory(context=context), "events"
            except Exception as exc:   # a broken build of the experimental executor
                if choice == "events":
                    raise ExecutorChoiceError(f"{ENV}=events: rclpy's EventsExecutor does not start: {exc}") from exc
        elif choice == "events":
            raise ExecutorChoiceError(f"{ENV}=events: this rclpy has no rclpy.experimental.EventsExecutor "
                                      f"(use auto or single_threaded)")
    return SingleThreadedExecutor(context=context), "single_threaded"
