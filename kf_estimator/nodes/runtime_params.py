"""Runtime parameter changes of an estimator node (``ros2 param set``, any SetParameters client).

Every change is checked with the start-up rules (:meth:`ParamSpec.validate`, the common rule,
the model and channel checks) before it is accepted; a refused change answers
``successful: false`` with a reason naming the parameter, what is expected and the value found,
and changes nothing. rclpy itself refuses the read-only parameters (every parameter that is not
``runtime_changeable``) and values of a declared range's own type outside it.

An accepted change is applied under the node's lock, so between two steps (never inside one):

    correction_every, mahalanobis_gate, sensor_timeout, frame_id   taken by the next step
    horizon            taken by the next step (only between values > 0, or 0 to 0: the forecast
                       publishers exist when the node started with a horizon)
    diagnostics_period the /diagnostics timer is remade
    Q, R               a new estimator of the running model (not read from its file again)
                       goes on from the running state (x, P)
    model_file         the model is loaded, checked against the node's channels and period and
                       the estimator built on it first; then the buffered messages are
                       processed with the old model, the new one takes over and its state
                       restarts (``model_swaps`` in /diagnostics, one log line)

A node that is not configured (managed, before configure) keeps the checked values for its
configure transition.
"""
from __future__ import annotations

from typing import Any, Callable

from rcl_interfaces.msg import SetParametersResult
from rclpy.parameter import Parameter

from ..errors import KfEstimatorError
from ..estimators.guard import MahalanobisGate
from .common_params import check_common
from .managed import USER_ERRORS
from .params import ParameterError, ros_value
from .scheduler import seconds_to_ns

REBUILD = ("model_file", "Q", "R")   # the changes that need a new estimator


class RuntimeParameters:
    """The on-set-parameters callback of :class:`~kf_estimator.nodes.base.EstimatorNode`."""

    def _on_set_parameters(self: Any, params: list[Parameter]) -> SetParametersResult:
        specs = {s.name: s for s in self.parameter_specs()}
        mine = [p for p in params if p.name in specs]
        if not mine:   # ROS's own (use_sim_time, qos_overrides.* as they are declared)
            return SetParametersResult(successful=True)
        try:
            changed = {}
            for p in mine:
                if p.type_ == Parameter.Type.NOT_SET:
                    raise ParameterError(p.name, f"{specs[p.name].expected()} (a running node's parameter stays "
                                         "declared: give a value)", None)
                if not specs[p.name].runtime_changeable:   # rclpy refuses read-only ones before this
                    raise ParameterError(p.name, "no change while the node runs (read-only)", ros_value(p.value))
                changed[p.name] = specs[p.name].validate(ros_value(p.value))
            values = {**self.values, **changed}
            check_common(values)
            apply = self._prepare_change(values, changed)
        except USER_ERRORS as exc:
            self.get_logger().warning(f"parameter change refused: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        with self._lock:
            apply()
            self.values = values
        self.get_logger().info("parameters set: " + ", ".join(f"{k}={v!r}" for k, v in changed.items()))
        return SetParametersResult(successful=True)

    def _prepare_change(self: Any, values: dict[str, Any], changed: dict[str, Any]) -> Callable[[], None]:
        """Check ``changed`` (name -> validated value) in the context of all ``values``; the
        function that applies it (under the lock). Raises KfEstimatorError when it does not fit."""
        built = None
        if any(name in changed for name in REBUILD):
            try:
                built = self._rebuild(values, changed)
            except USER_ERRORS as exc:
                name = "model_file" if "model_file" in changed else next(n for n in REBUILD if n in changed)
                prefix = f"parameter '{name}': " if not str(exc).startswith(f"parameter '{name}'") else ""
                raise _Refused(f"{prefix}{exc}") from None
        if not self.configured:
            return lambda: None
        if built is not None and seconds_to_ns(built[3].Ts) != self.period_ns:
            raise _Refused(f"parameter 'model_file': the estimator's period on {values['model_file']!r} is "
                           f"{built[3].Ts:g} s, the running one {self.period_ns * 1e-9:g} s (prediction_period is "
                           "read-only: restart the node for another period)")
        started = self.outputs.horizon
        if "horizon" in changed and (changed["horizon"] > 0) != (started > 0):
            raise _Refused(f"parameter 'horizon': expected {'an integer > 0' if started else '0'} (the node started "
                           f"with horizon {started}: the ~/forecast publishers {'exist' if started else 'do not exist'}"
                           f"), found integer {changed['horizon']}")

        def apply() -> None:
            if built is not None:
                if "model_file" in changed:
                    self._swap_model(*built, path=values["model_file"])
                else:
                    self._swap_estimator(built[3])
            self._retune(values, changed)
        return apply

    def _rebuild(self: Any, values: dict[str, Any], changed: dict[str, Any]) -> tuple:
        """(model, input channels, output channels, estimator) for a change in :data:`REBUILD`: a
        Q / R change of a running node keeps its model and channels (the file is not read again:
        it may have changed on disk since the model was loaded); a new ``model_file``, or a node
        not configured yet, builds everything from the file."""
        if "model_file" in changed or not self.configured:
            return self._build(values)
        return self.model, self.input_channels, self.output_channels, self._make_estimator(values, self.model)

    def _retune(self: Any, v: dict[str, Any], changed: dict[str, Any]) -> None:
        """Take the changed values that need no new estimator."""
        self.every = int(v["correction_every"])
        self.horizon = int(v["horizon"])
        if "mahalanobis_gate" in changed:
            self.gate = MahalanobisGate(v["mahalanobis_gate"]) if v["mahalanobis_gate"] > 0 else None
        self.watch.timeout = seconds_to_ns(v["sensor_timeout"])
        self.outputs.retune(self.model.n, self.horizon, v["frame_id"])
        if "diagnostics_period" in changed and self.active:
            self._activity.remove(self._diagnostics_timer)
            self.destroy_timer(self._diagnostics_timer)
            self._start_diagnostics_timer(v["diagnostics_period"])

    def _swap_estimator(self: Any, estimator: Any) -> None:
        """Go on from the running state with ``estimator`` (same model; new Q / R)."""
        old = self.estimator
        estimator.health = old.health
        estimator.reset(x0=old.x.copy(), P0=old.P.copy())
        self.estimator = estimator

    def _swap_model(self: Any, model: Any, inputs: list, outputs: list, estimator: Any, path: str) -> None:
        """Process the buffer with the old model, then run ``estimator`` on ``model`` from its initial state."""
        if not self._timer_mode:
            self._release(flush=True)
        old = self.model
        estimator.health = self.estimator.health
        self.model, self.input_channels, self.output_channels, self.estimator = model, inputs, outputs, estimator
        self._restart_state()
        self.model_swaps += 1
        self.get_logger().info(f"model swap {self.model_swaps}: '{old.name}' (n={old.n}) -> '{model.name}' "
                               f"(n={model.n}) from {path!r}; the state restarts")


class _Refused(KfEstimatorError):
    """A runtime change that does not fit the running node (the message names the parameter)."""
