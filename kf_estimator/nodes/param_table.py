"""The parameter tables of docs/nodes.md, generated from the nodes' ParamSpec tables.

``python -m kf_estimator.nodes.param_table`` prints the markdown that docs/nodes.md holds
between ``<!-- BEGIN PARAMETERS -->`` and ``<!-- END PARAMETERS -->`` (a test keeps the two equal).
"""
from __future__ import annotations

from typing import Sequence

from .armax_rls_node import ArmaxRlsNode
from .base import EstimatorNode
from .common_params import COMMON
from .ekf_node import EKFNode
from .kalman_node import KalmanNode
from .params import ParamSpec, format_value
from .pf_node import PFNode
from .ukf_node import UKFNode

NODES: tuple[type[EstimatorNode], ...] = (KalmanNode, EKFNode, UKFNode, PFNode, ArmaxRlsNode)
BEGIN, END = "<!-- BEGIN PARAMETERS -->", "<!-- END PARAMETERS -->"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def runtime(spec: ParamSpec) -> str:
    """``changeable`` or ``read-only`` (the descriptor's read_only)."""
    return "changeable" if spec.runtime_changeable else "read-only"


def table(specs: Sequence[ParamSpec]) -> str:
    """A markdown table of ``specs``: parameter, default, accepted values, meaning."""
    lines = ["| parameter | default | accepts | at run time | meaning |", "|---|---|---|---|---|"]
    lines += [f"| `{s.name}` | {_cell(format_value(s.default))} | {_cell(s.expected())} | {runtime(s)} | "
              f"{_cell(s.description)} |" for s in specs]
    return "\n".join(lines)


def markdown(nodes: Sequence[type[EstimatorNode]] = NODES) -> str:
    """The parameters section: the common table, each node's own table and its other defaults."""
    parts = ["### Common parameters (every node)", "", table(COMMON)]
    for cls in nodes:
        parts += ["", f"### `{cls.NODE_NAME}` (estimator `{cls.ESTIMATOR}`)", ""]
        changed = [s for s in cls.common_specs() if s.name in cls.DEFAULTS]
        if changed:
            parts += ["Common parameters with another default here: " + ", ".join(
                f"`{s.name}` = {_cell(format_value(s.default))}" for s in changed) + ".", ""]
        parts.append(table(cls.PARAMETERS) if cls.PARAMETERS else "No parameters of its own.")
    return "\n".join(parts) + "\n"


def main() -> int:
    """Print :func:`markdown`."""
    print(markdown(), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
