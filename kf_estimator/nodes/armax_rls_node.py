"""``armax_rls_node``: recursive ARMAX estimation feeding a time-varying Kalman filter (seed 000).

Estimator: :mod:`kf_estimator.estimators.armax_tvkf` (factory kind ``"armax"``). Own parameters:
``orders`` [na, nb, nc, nk] (m inputs: [na, nb_1..nb_m, nc, nk_1..nk_m]), ``forgetting_factor``,
``initial_parameters`` (theta(0) in a, b, c order), ``initial_covariance`` (1, d or d*d numbers),
``variance_window`` (samples), ``initial_noise_variance``. ``model_file: ""`` (config default)
runs without a model (then ``prediction_period`` = the ARMAX sample time is required); a model
file with an ARMAX ``polynomial`` initialises theta, orders and sigma^2 from it.

Topics in addition to the base's (all on every step, after ~/predicted of the same step):

    ~/parameters            std_msgs/Float64MultiArray  theta (d,); layout.dim[0].label = the names
                                                        comma-separated, e.g. "a1,a2,b1,b2,c1"
    ~/parameter_variance    std_msgs/Float64MultiArray  diagonal of the parameter covariance, same layout
    ~/output_error_variance std_msgs/Float64            moving variance of the last variance_window innovations
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension

from ..estimators.armax_rls import ArmaxOrders
from ..estimators.armax_tvkf import build_armax
from ..model.model_file import load_model
from ..model.statespace import Signal, StateSpaceModel
from .base import EstimatorNode, StartupError, run_node
from .params import ParamSpec


class ArmaxRlsNode(EstimatorNode):
    """Recursive ARMAX + time-varying Kalman filter node (module docstring)."""

    NODE_NAME = "armax_rls_node"
    ESTIMATOR = "armax"
    PARAMETERS = (
        ParamSpec("orders", "float_list", [2, 2, 1, 1], "ARMAX orders [na, nb, nc, nk] (integers)"),
        ParamSpec("forgetting_factor", "float", 0.99, "RLS forgetting factor lambda in (0, 1]",
                  minimum=0.0, strict=True),
        ParamSpec("initial_parameters", "float_list", None, "theta(0) [a.., b.., c..]", optional=True),
        ParamSpec("initial_covariance", "float_list", None, "RLS P(0): 1, d or d*d numbers (default 1e4)",
                  optional=True),
        ParamSpec("variance_window", "int", 100, "samples in the moving output-error variance", minimum=2),
        ParamSpec("initial_noise_variance", "float", None, "sigma^2 before the first estimate",
                  optional=True, minimum=0.0, strict=True),
    )

    def estimator_options(self, values: dict[str, Any]) -> dict[str, Any]:
        orders, cov = self._orders(values["orders"]), values["initial_covariance"]
        if cov is not None:
            try:
                d = ArmaxOrders.parse(orders, len(values["inputs"])).d
            except ValueError as exc:
                raise StartupError(f"parameter {exc}") from None
            cov = cov[0] if len(cov) == 1 else (np.reshape(cov, (d, d)) if len(cov) == d * d else cov)
        options = {"orders": orders, "forgetting_factor": values["forgetting_factor"],
                   "initial_parameters": values["initial_parameters"], "initial_covariance": cov,
                   "variance_window": values["variance_window"]}
        if values["initial_noise_variance"] is not None:
            options["initial_noise_variance"] = values["initial_noise_variance"]
        return options

    def _orders(self, flat: Sequence[float]) -> list[Any]:
        m = len(self.values["inputs"])
        if len(flat) != 2 + 2 * m:
            raise StartupError(f"parameter 'orders': expected {2 + 2 * m} integers [na, nb x{m}, nc, nk x{m}] "
                               f"for {m} input(s), found {list(flat)}")
        nb, nk = list(flat[1:1 + m]), list(flat[2 + m:])
        return [flat[0], nb if m > 1 else nb[0], flat[1 + m], nk if m > 1 else nk[0]]

    def load_model(self, path: str) -> StateSpaceModel:
        v = self.values
        if v["model_file"]:
            return load_model(path)
        try:
            est = build_armax(None, v["prediction_period"], orders=self._orders(v["orders"]),
                              initial_parameters=v["initial_parameters"])
        except ValueError as exc:
            raise StartupError(f"armax_rls_node without model_file: {exc}") from None
        io = {"inputs": [Signal(c.split(":")[-1]) for c in v["inputs"]],
              "outputs": [Signal(c.split(":")[-1]) for c in v["outputs"]][:1]}
        return est.current_model(name="armax_rls", **io)

    def publish_step(self, t: int, result: Any, forecast: Any) -> None:
        super().publish_step(t, result, forecast)
        est = self.estimator
        label = ",".join(est.parameter_names)
        for pub, values in ((self.pub_parameters, est.parameters), (self.pub_parameter_var, est.parameter_variances())):
            msg = Float64MultiArray()
            msg.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=len(values))]
            msg.data = [float(x) for x in values]
            pub.publish(msg)
        self.pub_oe_var.publish(Float64(data=float(est.output_error_variance)))

    def _make_publishers(self) -> None:
        super()._make_publishers()
        qos = self._qos_out()
        self.pub_parameters = self.create_publisher(Float64MultiArray, "~/parameters", qos)
        self.pub_parameter_var = self.create_publisher(Float64MultiArray, "~/parameter_variance", qos)
        self.pub_oe_var = self.create_publisher(Float64, "~/output_error_variance", qos)


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``armax_rls_node``."""
    return run_node(ArmaxRlsNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
