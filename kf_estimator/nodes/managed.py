"""The lifecycle transitions of an estimator node started with ``managed: true``.

A managed node is an rclpy lifecycle node (``~/change_state``, ``~/get_state``, ...) that starts
unconfigured; the transitions map onto the node's parts::

    configure   load and check the model and parameters, build the estimator, the time
                ordering and the publishers (nothing is subscribed yet)
    activate    subscriptions and timers: the node steps and publishes
    deactivate  process what the reorder buffer holds, then stop stepping (subscriptions and
                timers go); the estimator keeps its state
    cleanup     drop the estimator, the publishers, the reset service and the name-clash
                timer (back to unconfigured)
    shutdown    from any state: deactivate and clean up as needed, then finalized
    error       (an unexpected exception in a transition) clean up, back to unconfigured

A transition that fails on a user's error (a model file that does not load, a model that does
not fit the channels) logs one line and returns FAILURE; an unexpected exception logs its
traceback and returns ERROR. Neither ends the process. A plain node (``managed: false``) runs
the configure and activate parts itself at construction.
"""
from __future__ import annotations

import traceback
from typing import Any, Callable

from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn

from ..errors import KfEstimatorError

#: the user errors a set-up step raises (the model and data layers' own derive from the root)
USER_ERRORS = (KfEstimatorError,)


class ManagedTransitions:
    """The lifecycle callbacks of :class:`~kf_estimator.nodes.base.EstimatorNode` (module docstring)."""

    def _transition(self: Any, name: str, fn: Callable[[], None],
                    undo: Callable[[], None] | None = None) -> TransitionCallbackReturn:
        """Run ``fn``; on a user's error log it, ``undo`` what it made and return FAILURE (the state
        machine goes back to the state before the transition)."""
        try:
            fn()
        except USER_ERRORS as exc:
            self.get_logger().error(f"{name} failed: {exc}")
            if undo is not None:
                undo()
            return TransitionCallbackReturn.FAILURE
        except Exception:
            self.get_logger().error(f"{name}: unexpected error (a bug: please report)\n{traceback.format_exc()}")
            return TransitionCallbackReturn.ERROR
        self.get_logger().info(f"{name}: done")
        return TransitionCallbackReturn.SUCCESS

    def on_configure(self: Any, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("configure", self._configure, self._cleanup)

    def on_activate(self: Any, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("activate", self._reactivate, self._deactivate)

    def on_deactivate(self: Any, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("deactivate", self._deactivate)

    def on_cleanup(self: Any, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("cleanup", self._cleanup)

    def on_shutdown(self: Any, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("shutdown", self._cleanup)

    def on_error(self: Any, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._cleanup()
        except Exception:
            self.get_logger().error(f"error processing: cleanup failed\n{traceback.format_exc()}")
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def lifecycle_state(self: Any) -> str:
        """The lifecycle state's label (``unconfigured``, ``inactive``, ``active``, ``finalized``);
        a plain node is ``active`` once built."""
        if not self.managed:
            return "active" if self.active else "unconfigured"
        return self._state_machine.current_state[1]

    def finish(self: Any) -> None:
        """At the process's end: a managed node not yet finalized takes the shutdown transition."""
        if self.managed and self.lifecycle_state() in ("unconfigured", "inactive", "active"):
            self.trigger_shutdown()

    # -- the parts ---------------------------------------------------------------------
    def _reactivate(self: Any) -> None:
        """Activation after an inactive spell: the estimator keeps its state, the grid starts anew
        from the next message (time went on while inactive), then :meth:`_activate`."""
        if self.counters.steps:
            with self._lock:
                self._new_timeline()
                self.watch.reset()
                self._tick_last = None
        self._activate()

    def _deactivate(self: Any) -> None:
        """Process the reorder buffer, then drop the subscriptions and timers (the state stays)."""
        if self.active:
            self.flush()
        for timer in self._activity:
            self.destroy_timer(timer)
        self._activity = []
        self._unsubscribe_all()
        self.active = False

    def _cleanup(self: Any) -> None:
        """Deactivate if active, then drop the publishers, the reset service, the name-clash timer
        and the estimator."""
        self._deactivate()
        before = getattr(self, "_unconfigured_publishers", None)
        if before is not None:   # None: never configured, no configured publisher to drop
            for pub in [p for p in self.publishers if p not in before]:
                self.destroy_publisher(pub)
        service = getattr(self, "_reset_service", None)
        if service is not None:
            self.destroy_service(service)
            self._reset_service = None
        clash = getattr(self, "name_clash", None)
        if clash is not None:
            clash.stop()
        self.estimator = None
        self.configured = False
