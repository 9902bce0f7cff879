"""``ukf_node``: the unscented Kalman filter; own parameters alpha, beta, kappa."""
from __future__ import annotations

from typing import Any, Sequence

from .base import EstimatorNode
from .params import ParamSpec
from .runner import run_node


class UKFNode(EstimatorNode):
    """Unscented Kalman filter node (sigma-point parameters as in Wan & van der Merwe)."""

    NODE_NAME = "ukf_node"
    ESTIMATOR = "ukf"
    PARAMETERS = (
        ParamSpec("alpha", "float", 1.0, "sigma-point spread", minimum=0.0, strict=True),
        ParamSpec("beta", "float", 2.0, "prior distribution knowledge (2: Gaussian)", minimum=0.0),
        ParamSpec("kappa", "float", 0.0, "secondary scaling"),
    )

    def estimator_options(self, values: dict[str, Any]) -> dict[str, Any]:
        return {"alpha": values["alpha"], "beta": values["beta"], "kappa": values["kappa"]}


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``ukf_node``."""
    return run_node(UKFNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
