"""``pf_node``: the particle filter; own parameters particles, seed, resample_threshold, regularisation, proposal."""
from __future__ import annotations

from typing import Any, Sequence

from ..estimators.particle import PROPOSALS
from .base import EstimatorNode
from .params import ParamSpec
from .runner import run_node


class PFNode(EstimatorNode):
    """Particle filter node (seeded: the same bag gives the same numbers)."""

    NODE_NAME = "pf_node"
    ESTIMATOR = "pf"
    PARAMETERS = (
        ParamSpec("particles", "int", 1000, "number of particles", minimum=2, maximum=1_000_000),
        ParamSpec("seed", "int", 0, "random seed", minimum=0),
        ParamSpec("resample_threshold", "float", 0.5,
                  "resample when the effective sample size falls below this fraction", minimum=0.0, maximum=1.0),
        ParamSpec("regularisation", "float", 1.0,
                  "kernel bandwidth factor of the jitter after resampling (regularised PF; 0: off)", minimum=0.0),
        ParamSpec("proposal", "string", "optimal",
                  "optimal: weight by y(k) before drawing x(k) given x(k-1), y(k); bootstrap: draw from the "
                  "transition, then weight", choices=PROPOSALS),
    )

    def estimator_options(self, values: dict[str, Any]) -> dict[str, Any]:
        return {"particles": values["particles"], "seed": values["seed"],
                "resample_threshold": values["resample_threshold"], "regularisation": values["regularisation"],
                "proposal": values["proposal"]}


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``pf_node``."""
    return run_node(PFNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
