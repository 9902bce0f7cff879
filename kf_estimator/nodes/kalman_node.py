"""``kalman_node``: the linear Kalman filter (time-varying, steady-state or the model's own gain)."""
from __future__ import annotations

from typing import Any, Sequence

from .base import EstimatorNode
from .params import ParamSpec
from .runner import run_node


class KalmanNode(EstimatorNode):
    """Kalman filter node; own parameters: ``steady_state``, ``use_model_gain``."""

    NODE_NAME = "kalman_node"
    ESTIMATOR = "kalman"
    PARAMETERS = (
        ParamSpec("steady_state", "bool", False, "constant gains from the DARE instead of the time-varying filter"),
        ParamSpec("use_model_gain", "bool", False, "use the model's identified innovations gain K"),
    )

    def estimator_options(self, values: dict[str, Any]) -> dict[str, Any]:
        return {"steady_state": values["steady_state"], "use_model_gain": values["use_model_gain"]}


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``kalman_node``."""
    return run_node(KalmanNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
