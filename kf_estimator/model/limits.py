"""What a model file may hold: the one number conversion, the sample-time grid and the size bounds.

Every number of a model file goes through :func:`to_float`; the sample time through
:func:`check_sample_time`; the dimensions through :func:`check_dimension`. They raise
:class:`Refusal` with the reason only ("expected ..., found ..."); :mod:`.model_file` adds the file
and key to make a :class:`~kf_estimator.model.model_file.ModelFileError`.

Bounds (the reasons are in the constants' comments):

- ``TS_MIN <= Ts <= TS_MAX`` seconds, and ``Ts`` within ``TS_GRID_TOLERANCE`` (relative) of a whole
  number of nanoseconds;
- at most ``MAX_STATES`` states, ``MAX_INPUTS`` inputs and ``MAX_OUTPUTS`` outputs.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..found import found_repr

#: shortest sample time (s): below it a node's timer and the 1 ns stamp grid cannot keep up
TS_MIN = 1e-6
#: longest sample time (s): one hour; longer periods are not a filter's sampling
TS_MAX = 3600.0
#: the nodes run on integer nanoseconds: rounding Ts to the grid may change it by this fraction at most
TS_GRID_TOLERANCE = 1e-6
#: most states: loading a dense model file and the nodes' start-up design (rank checks and the
#: Riccati equation) take about a second at 100 states and grow as n^3 (several seconds at 150,
#: about ten at 200 on a two-core machine)
MAX_STATES = 100
#: most inputs and outputs (the design's rank checks and Riccati equation grow with them too)
MAX_INPUTS = 100
MAX_OUTPUTS = 100


class Refusal(Exception):
    """A value a model file may not hold; the message says what was expected and what was found."""


def to_float(value: Any, allow_inf: bool = False) -> float:
    """``value`` (int, float or numpy scalar, not bool) as a float; :class:`Refusal` otherwise.

    Non-finite values are refused unless ``allow_inf`` (then ``inf`` and the strings ``inf``,
    ``-inf`` are accepted, NaN never); an integer beyond the float range is refused as an overflow.
    """
    if isinstance(value, str) and allow_inf and value.strip().lower().lstrip("+-.") == "inf":
        return -math.inf if value.strip().startswith("-") else math.inf
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise Refusal(f"expected a number, found {describe(value)}{_text_number_hint(value)}")
    try:
        x = float(value)
    except OverflowError:
        raise Refusal(f"expected a number within the 64-bit float range (|x| <= 1.8e308), found an integer "
                      f"of about {int(int(value).bit_length() * math.log10(2)) + 1} digits (overflow)") from None
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise Refusal(f"expected a finite number, found {x}")
    return x


def _text_number_hint(value: Any) -> str:
    """Why a number written as ``1e-3`` arrives as a string (YAML 1.1 floats need a dot)."""
    if isinstance(value, str) and len(value) < 40:
        try:
            float(value)
        except ValueError:
            return ""
        return " (YAML reads it as text: write a float with a dot and a signed exponent, e.g. 1.0e-3)"
    return ""


def check_sample_time(value: Any) -> float:
    """The sample time ``value`` (s) as a float on the nanosecond grid, within [TS_MIN, TS_MAX]."""
    try:
        ts = to_float(value)
    except Refusal as exc:
        raise Refusal(f"a discrete model needs a sample time in seconds: {exc}") from None
    if not TS_MIN <= ts <= TS_MAX:
        raise Refusal(f"expected a sample time {TS_MIN:g} s <= Ts <= {TS_MAX:g} s, found {ts!r}")
    ns = ts * 1e9
    whole = round(ns)
    if abs(ns - whole) > TS_GRID_TOLERANCE * ns:
        raise Refusal(f"expected a sample time on the 1 ns grid (within a relative {TS_GRID_TOLERANCE:g}, "
                      f"e.g. {whole * 1e-9!r} s), found {ts!r} ({ns:.3f} ns)")
    return ts


def check_dimension(count: int, bound: int, what: str) -> None:
    """Refuse more than ``bound`` ``what`` (``"states"``) with the reason for the bound."""
    if count > bound:
        raise Refusal(f"expected at most {bound} {what} (larger models take too long to load and design; "
                      f"see kf_estimator.model.limits), found {count}")


def describe(value: Any) -> str:
    """What was found, for messages: the type and a bounded repr, or the shape of a list/array."""
    if isinstance(value, (list, tuple)):
        if value and all(isinstance(r, (list, tuple)) for r in value):
            widths = sorted({len(r) for r in value})
            w = str(widths[0]) if len(widths) == 1 else "ragged " + "/".join(map(str, widths[:4]))
            return f"a {len(value)} x {w} matrix"
        return f"a list of {len(value)}"
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape}"
    return f"{type(value).__name__} {found_repr(value)}"
