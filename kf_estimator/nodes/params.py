"""Node parameters: one :class:`ParamSpec` per parameter, declaration and validation.

Every parameter is declared with dynamic typing (so a params file may give ``1`` where
``1.0`` is meant) and then validated here; a wrong type, shape or range raises
:class:`ParameterError` naming the parameter, what was expected and the value found.
Validation is plain Python (rclpy is imported only by :func:`declare`).

A :class:`ParamSpec` carries everything a parameter's contract needs (type, range, choices,
description, whether it may change while the node runs): the ROS parameter descriptor
(:func:`descriptor`), the start-up and on-set-parameters checks (:meth:`ParamSpec.validate`),
docs/nodes.md's tables and ``--help`` are all derived from it.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..errors import KfEstimatorError


class ParameterError(KfEstimatorError):
    """A parameter with a wrong type, shape or range; the message names it."""

    def __init__(self, name: str, expected: str, value: Any) -> None:
        super().__init__(f"parameter '{name}': expected {expected}, found {describe(value)}")
        self.name = name


KINDS = {
    "float": "a number",
    "int": "an integer",
    "bool": "true or false",
    "string": "a string",
    "string_list": "a list of strings",
    "float_list": "a list of numbers",
}


def describe(value: Any) -> str:
    """What a parameter value is, the way ROS types it (``integer 3``, ``string 'x'``, ...)."""
    if value is None:
        return "nothing (parameter not set)"
    if isinstance(value, bool):
        return f"bool {str(value).lower()}"
    if isinstance(value, int):
        return f"integer {value}"
    if isinstance(value, float):
        return f"double {value!r}"
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, (bytes, bytearray)):
        return f"byte array of {len(value)}"
    if isinstance(value, Iterable):
        items = list(value)
        kinds = sorted({type(x).__name__.replace("str", "string").replace("int", "integer")
                        .replace("float", "double") for x in items})
        shown = ", ".join(repr(x) for x in items[:6]) + (", ..." if len(items) > 6 else "")
        return f"{'/'.join(kinds) or 'empty'} array of {len(items)} [{shown}]"
    return f"{type(value).__name__} {value!r}"


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: ``kind`` (see KINDS), default, description and range / choice rules.

    ``optional``: None (not set) is allowed and means "use the model's / built-in value".
    ``minimum`` (with ``strict``: > instead of >=) and ``maximum`` (<=) apply to float and int kinds.
    ``runtime_changeable``: the node takes a new value while it runs (validated by the same rules);
    every other parameter is read-only once declared.
    """

    name: str
    kind: str
    default: Any
    description: str
    optional: bool = False
    minimum: float | None = None
    strict: bool = False
    choices: tuple[str, ...] | None = None
    runtime_changeable: bool = False
    maximum: float | None = None

    def _bound(self, x: float) -> str:
        return str(int(x)) if self.kind == "int" else f"{x:g}"

    def expected(self) -> str:
        """Human description of what is accepted."""
        text = KINDS[self.kind]
        low, high = self.minimum, self.maximum
        if low is not None and high is not None:
            text += f" in {'(' if self.strict else '['}{self._bound(low)}, {self._bound(high)}]"
        elif low is not None:
            text += f" {'>' if self.strict else '>='} {self._bound(low)}"
        elif high is not None:
            text += f" <= {self._bound(high)}"
        if self.choices:
            text += " (one of " + ", ".join(repr(c) for c in self.choices) + ")"
        if self.optional:
            text += " or unset"
        return text

    def validate(self, value: Any) -> Any:
        """The converted value (float for numbers, list for lists) or ParameterError."""
        if value is None:
            if self.optional:
                return None
            raise ParameterError(self.name, self.expected(), value)
        bad = ParameterError(self.name, self.expected(), value)
        if self.kind == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise bad
            value = float(value)
        elif self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                if isinstance(value, float) and value.is_integer():
                    value = int(value)
                else:
                    raise bad
        elif self.kind == "bool":
            if not isinstance(value, bool):
                raise bad
        elif self.kind == "string":
            if not isinstance(value, str):
                raise bad
        elif self.kind == "string_list":
            if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
                raise bad
            value = list(value)
            if not all(isinstance(x, str) for x in value):
                raise bad
        elif self.kind == "float_list":
            if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    value = [value]
                else:
                    raise bad
            value = list(value)
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in value):
                raise bad
            value = [float(x) for x in value]
        else:  # pragma: no cover - programming error
            raise ValueError(f"unknown parameter kind {self.kind!r}")
        if self.kind in ("float", "int"):
            if self.minimum is not None and (value < self.minimum or (self.strict and value == self.minimum)):
                raise bad
            if self.maximum is not None and value > self.maximum:
                raise bad
        if self.choices is not None and value not in self.choices:
            raise bad
        return value


def format_value(value: Any) -> str:
    """A default as a params file writes it, in backquotes (``unset`` for None)."""
    if value is None:
        return "unset"
    return f"`{json.dumps(list(value) if isinstance(value, tuple) else value)}`"


def with_defaults(specs: Sequence[ParamSpec], defaults: Mapping[str, Any], owner: str = "") -> tuple[ParamSpec, ...]:
    """``specs`` with the defaults of ``defaults`` (name -> value) applied; every name must be a spec's."""
    unknown = set(defaults) - {s.name for s in specs}
    if unknown:  # pragma: no cover - programming error
        raise ValueError(f"{owner} defaults name no parameter: {sorted(unknown)}")
    return tuple(replace(s, default=defaults[s.name]) if s.name in defaults else s for s in specs)


def validate_all(specs: Sequence[ParamSpec], values: dict[str, Any]) -> dict[str, Any]:
    """Validate ``values`` (name -> raw value; missing names take the default)."""
    return {s.name: s.validate(values.get(s.name, s.default)) for s in specs}


def unknown_names(specs: Sequence[ParamSpec], given: Iterable[str]) -> list[str]:
    """Names in ``given`` that no spec declares (ROS built-ins and qos_overrides.* excepted)."""
    known = {s.name for s in specs} | {"use_sim_time", "start_type_description_service"}
    return sorted(n for n in given if n not in known and not n.startswith("qos_overrides."))


INT64_MAX = 2 ** 63 - 1


def descriptor(spec: ParamSpec) -> Any:
    """The rcl_interfaces ParameterDescriptor of ``spec``: description, what it accepts (as
    ``additional_constraints``), read-only unless runtime-changeable, and the numeric range
    (dynamic typing: a params file may give ``1`` for ``1.0``; the node's checks convert).

    rclpy checks a range only against a value of the range's own type and treats both ends as
    inclusive; :meth:`ParamSpec.validate` (the node's on-set check) covers the rest."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    out = ParameterDescriptor(name=spec.name, description=spec.description, additional_constraints=spec.expected(),
                              read_only=not spec.runtime_changeable, dynamic_typing=True)
    if spec.minimum is None and spec.maximum is None:
        return out
    if spec.kind == "int":
        low = -INT64_MAX - 1 if spec.minimum is None else int(spec.minimum)
        high = INT64_MAX if spec.maximum is None else int(spec.maximum)
        out.integer_range = [IntegerRange(from_value=low, to_value=high, step=1)]
    elif spec.kind == "float":
        low = -math.inf if spec.minimum is None else float(spec.minimum)
        high = math.inf if spec.maximum is None else float(spec.maximum)
        out.floating_point_range = [FloatingPointRange(from_value=low, to_value=high, step=0.0)]
    return out


def ros_value(value: Any) -> Any:
    """An rclpy parameter value as validate expects it (arrays as lists)."""
    if value is not None and not isinstance(value, (str, bool, int, float)):
        return list(value)
    return value


def declare(node: Any, specs: Sequence[ParamSpec], overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Declare every spec on an rclpy node (:func:`descriptor`) and return the raw values.

    ``overrides`` (name -> the value the node was started with) are validated first, so that
    a value outside a descriptor's range gets this module's one-line ParameterError instead of
    rclpy's exception."""
    for spec in specs:
        if overrides and spec.name in overrides:
            spec.validate(ros_value(overrides[spec.name]))
    raw = {}
    for spec in specs:
        default = list(spec.default) if isinstance(spec.default, (list, tuple)) else spec.default
        param = node.declare_parameter(spec.name, default, descriptor(spec))
        raw[spec.name] = ros_value(param.value)
    return raw


def matrix_param(name: str, values: Sequence[float] | None, sizes: Sequence[int]) -> list | None:
    """A flat list parameter as a diagonal (``k`` numbers) or a full row-major k x k matrix
    (``k * k`` numbers), for ``k`` in ``sizes``; None stays None. Values are checked later by
    the estimator (symmetry, positive semi-definiteness)."""
    if values is None:
        return None
    values = [float(v) for v in values]
    if len(values) in sizes:
        return values
    for k in sizes:
        if len(values) == k * k:
            return np.asarray(values).reshape(k, k).tolist()
    want = " or ".join(f"{k} numbers (diagonal) or {k * k} ({k} x {k}, row-major)" for k in sorted(set(sizes)))
    raise ParameterError(name, want, values)
