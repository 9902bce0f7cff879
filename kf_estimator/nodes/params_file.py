"""The params-file pre-check made before ROS starts (no rclpy).

Every ``--params-file`` is first read with the package's bounded YAML loader
(:mod:`kf_estimator.yamlio`): a file that is missing, not UTF-8, too large, nested too deeply,
holding anchors / aliases (an alias bomb would expand in rcl's parser) or not valid YAML is
reported in one line before rcl sees it. Then rcl's own gaps: its parser refuses a list mixing
element types without naming the parameter, and drops an empty list (the parameter silently
keeps its default); :func:`check_params_files` reports both by parameter name. Every other
problem (types, shapes, ranges) is left to :func:`~kf_estimator.nodes.params.validate_all`
after rclpy.init.
"""
from __future__ import annotations

from typing import Any, Sequence

from ..yamlio import YamlFileError, load_yaml_file
from .params import ParamSpec, describe


def params_files(args: Sequence[str]) -> list[str]:
    """The ``--params-file FILE`` paths among the ROS arguments of ``args``."""
    out, ros = [], False
    for i, arg in enumerate(args):
        if arg == "--ros-args":
            ros = True
        elif arg == "--":
            ros = False
        elif ros and arg == "--params-file" and i + 1 < len(args):
            out.append(args[i + 1])
    return out


def check_params_files(args: Sequence[str], specs: Sequence[ParamSpec]) -> str | None:
    """One line naming the first ``--params-file`` of ``args`` the bounded loader refuses, or the
    first parameter rcl would refuse without naming it (a list mixing types) or silently drop
    (an empty list); None when fine.

    Parameters
    ----------
    args
        The command line (program name included), ROS arguments after ``--ros-args``.
    specs
        The node's parameter specifications (they name what is expected).
    """
    known = {s.name: s for s in specs}
    for path in params_files(args):
        try:
            doc = load_yaml_file(path, "params file")
        except YamlFileError as exc:
            return str(exc)
        for name, value in ros_parameters(doc):
            if not isinstance(value, list):
                continue
            spec = known.get(name)
            if not value:
                expected = spec.expected() if spec is not None else "a non-empty list"
                return (f"params file {path}: parameter '{name}': expected {expected}, found an empty list "
                        "(rcl drops it, so the parameter would silently keep its default: give values or "
                        "remove the line)")
            kinds = {yaml_kind(x) for x in value}
            if len(kinds) > 1:
                expected = spec.expected() if spec is not None else "a list of one type"
                hint = "; rcl needs every number written the same way, e.g. 1.0 instead of 1" if kinds == {
                    "integer", "double"} else ""
                return (f"params file {path}: parameter '{name}': expected {expected} (all elements of one "
                        f"type), found {describe(value)}{hint}")
    return None


def yaml_kind(x: Any) -> str:
    """The rcl parameter type of one YAML list element (``bool``, ``integer``, ``double``, ...)."""
    if isinstance(x, bool):
        return "bool"
    if isinstance(x, int):
        return "integer"
    if isinstance(x, float):
        return "double"
    return type(x).__name__


def ros_parameters(doc: Any) -> list[tuple[str, Any]]:
    """(name, value) of every parameter under any ``ros__parameters`` key of a params file;
    nested dictionaries below it give dotted names (``a.b``)."""
    out: list[tuple[str, Any]] = []
    if not isinstance(doc, dict):
        return out
    for key, val in doc.items():
        if key == "ros__parameters" and isinstance(val, dict):
            out += _flatten(val)
        elif isinstance(val, dict):
            out += ros_parameters(val)
    return out


def _flatten(params: dict, prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for key, val in params.items():
        name = f"{prefix}{key}"
        out += _flatten(val, name + ".") if isinstance(val, dict) else [(name, val)]
    return out
