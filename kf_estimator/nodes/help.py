"""``<node> --help``: the node's parameters from its ParamSpec table, printed without starting ROS."""
from __future__ import annotations

import textwrap
from typing import Sequence

from .params import ParamSpec, format_value

WIDTH = 100


def wants_help(args: Sequence[str]) -> bool:
    """``-h`` / ``--help`` among the arguments before ``--ros-args`` (the program name excluded)."""
    for arg in args[1:]:
        if arg == "--ros-args":
            return False
        if arg in ("-h", "--help"):
            return True
    return False


def help_text(prog: str, summary: str, specs: Sequence[ParamSpec]) -> str:
    """The usage, ``summary`` and one entry per parameter: name, default, what it accepts, whether
    it may change at run time, and its description (the text of ``ros2 param describe``)."""
    lines = [f"usage: {prog} [-h] [--ros-args [-p NAME:=VALUE]... [--params-file FILE]...]", "",
             *textwrap.wrap(summary, WIDTH), "",
             "With no parameters the node runs the robot-arm demo. Parameters (docs/nodes.md; `ros2 param describe`",
             "shows the same; read-only ones are set at start-up only; QoS per topic also with",
             "qos_overrides.<topic>.<subscription|publisher>.<history|depth|reliability|durability>):", ""]
    for s in specs:
        lines.append(f"  {s.name}  (default {format_value(s.default).strip('`')}; "
                     f"{'changeable at run time' if s.runtime_changeable else 'read-only'})")
        lines += textwrap.wrap(f"{s.expected()}: {s.description}", WIDTH, initial_indent=" " * 6,
                               subsequent_indent=" " * 6)
    return "\n".join(lines) + "\n"
