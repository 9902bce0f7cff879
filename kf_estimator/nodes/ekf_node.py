"""``ekf_node``: the extended Kalman filter (no parameters of its own)."""
from __future__ import annotations

from typing import Sequence

from .base import EstimatorNode
from .runner import run_node


class EKFNode(EstimatorNode):
    """Extended Kalman filter node; only the common parameters."""

    NODE_NAME = "ekf_node"
    ESTIMATOR = "ekf"


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``ekf_node``."""
    return run_node(EKFNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
