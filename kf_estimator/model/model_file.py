"""Read, validate and write the YAML model file ``kf_estimator/model/v1``.

One model per file; the contract between identification and every estimator::

    format: kf_estimator/model/v1
    name: linsys2
    domain: discrete            # or continuous
    Ts: 0.005                   # seconds; required for discrete, absent/null for continuous
    inputs:  [{name: torque, unit: N m}]
    outputs: [{name: motor_speed, unit: rad/s}]
    A: [[...], ...]             # n x n
    B: [[...], ...]             # n x m
    C: [[...], ...]             # p x n
    D: [[...], ...]             # p x m
    K: [[...], ...]             # n x p   } innovations form
    noise_variance: [[...]]     # p x p   }
    Q: ..., R: ..., N: ..., G:  # g x g, p x p, g x p, n x g (process/measurement form)
    x0: [...]                   # optional, n
    P0: [[...]]                 # optional, n x n
    parameters: [{name, value, std, min, max, fixed}]   # optional
    polynomial: {...}           # optional (ARX/ARMAX/OE/BJ coefficients)
    provenance: {...}           # method, data, fit, FPE, MSE, created, tool version
    extra: {...}                # anything else

Every violation raises :class:`ModelFileError` naming the key, what was expected and
what was found. The file is read by :func:`kf_estimator.yamlio.load_yaml_file` (no anchors or
aliases, bounded size and nesting); every number goes through one conversion, and the sample
time and the dimensions are bounded (:mod:`kf_estimator.model.limits`: 1 us <= Ts <= 1 h on the
1 ns grid, at most 100 states, 100 inputs and 100 outputs).
"""
from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import yaml

from ..errors import KfEstimatorError
from ..found import found_repr
from ..linalg import sym
from ..yamlio import YamlFileError, load_yaml_file
from .limits import MAX_INPUTS, MAX_OUTPUTS, MAX_STATES, Refusal, check_dimension, check_sample_time, to_float
from .limits import describe as _describe
from .statespace import FORMAT, Parameter, Signal, StateSpaceModel

REQUIRED = ("format", "name", "domain", "inputs", "outputs", "A", "B", "C", "D", "provenance")
OPTIONAL = ("Ts", "K", "noise_variance", "Q", "R", "N", "G", "x0", "P0",
            "parameters", "polynomial", "extra")
ALLOWED = frozenset(REQUIRED + OPTIONAL)
PARAMETER_KEYS = frozenset(("name", "value", "std", "min", "max", "fixed"))


class ModelFileError(KfEstimatorError):
    """A model file (or model) that breaks the v1 contract; the message names the key."""


def _number(where: str, key: str, value: Any, allow_inf: bool = False, entry: str = "") -> float:
    """The one conversion of a model-file number (see :func:`.limits.to_float`), naming the key
    (and the ``entry`` of a matrix, e.g. ``[0][2]``)."""
    try:
        return to_float(value, allow_inf)
    except Refusal as exc:
        raise ModelFileError(f"{where}: key '{key}'{' entry ' + entry if entry else ''}: {exc}") from None


def _bounded(where: str, key: str, count: int, bound: int, what: str) -> None:
    """Refuse a dimension over its bound (see :mod:`.limits`), naming the key."""
    try:
        check_dimension(count, bound, what)
    except Refusal as exc:
        raise ModelFileError(f"{where}: key '{key}': {exc}") from None


def _matrix(where: str, key: str, value: Any, rows: int | None, cols: int | None) -> np.ndarray:
    """Parse a list-of-lists matrix of finite numbers with the expected shape.

    ``rows``/``cols`` None means "any"; a 1 x 1 matrix may be written as a bare number.
    """
    want = f"{'?' if rows is None else rows} x {'?' if cols is None else cols}"
    if isinstance(value, bool):
        raise ModelFileError(f"{where}: key '{key}': expected a {want} matrix of numbers, found {_describe(value)}")
    if isinstance(value, (int, float)) and (rows in (None, 1)) and (cols in (None, 1)):
        value = [[value]]
    if not isinstance(value, (list, tuple, np.ndarray)):
        raise ModelFileError(f"{where}: key '{key}': expected a {want} matrix (list of rows), found {_describe(value)}")
    value = list(value)
    if rows == 0 or (len(value) == 0 and rows is None):
        return np.zeros((0, cols or 0))
    if not all(isinstance(r, (list, tuple, np.ndarray)) for r in value):
        raise ModelFileError(f"{where}: key '{key}': expected a {want} matrix (a list of rows), found {_describe(value)}")
    widths = {len(r) for r in value}
    if len(widths) != 1:
        raise ModelFileError(f"{where}: key '{key}': expected a {want} matrix, found {_describe(value)} (rows differ in length)")
    found_r, found_c = len(value), widths.pop()
    if (rows is not None and found_r != rows) or (cols is not None and found_c != cols and not (cols == 0 and found_c == 0)):
        raise ModelFileError(f"{where}: key '{key}': expected a {want} matrix, found {found_r} x {found_c}")
    out = np.empty((found_r, found_c))
    for i, row in enumerate(value):   # a finite float (the common entry) needs no conversion
        for j, x in enumerate(row):
            out[i, j] = x if type(x) is float and math.isfinite(x) else _number(where, key, x, entry=f"[{i}][{j}]")
    return out


def _vector(where: str, key: str, value: Any, length: int) -> np.ndarray:
    """Parse a flat list of ``length`` finite numbers."""
    if not isinstance(value, (list, tuple)) or any(isinstance(x, (list, tuple)) for x in value):
        raise ModelFileError(f"{where}: key '{key}': expected a list of {length} numbers, found {_describe(value)}")
    return _matrix(where, key, [list(value)], 1, length).reshape(-1)


def check_covariance(where: str, key: str, M: np.ndarray) -> None:
    """Raise unless ``M`` is symmetric positive semi-definite (relative tolerance 1e-9)."""
    scale = max(1.0, float(np.max(np.abs(M))) if M.size else 1.0)
    asym = float(np.max(np.abs(M - M.T))) if M.size else 0.0
    if asym > 1e-9 * scale:
        raise ModelFileError(f"{where}: key '{key}': expected a symmetric matrix, found asymmetry {asym:.3g}")
    if M.size:
        low = float(np.min(np.linalg.eigvalsh(sym(M))))
        if low < -1e-9 * scale:
            raise ModelFileError(
                f"{where}: key '{key}': expected a positive semi-definite covariance, "
                f"found smallest eigenvalue {low:.6g}"
            )


def _signals(where: str, key: str, value: Any) -> list[Signal]:
    if not isinstance(value, list):
        raise ModelFileError(f"{where}: key '{key}': expected a list of {{name, unit}}, found {_describe(value)}")
    out = []
    for i, item in enumerate(value):
        if isinstance(item, str):
            item = {"name": item}
        if not isinstance(item, dict) or not isinstance(item.get("name"), str) or not item["name"]:
            raise ModelFileError(f"{where}: key '{key}[{i}]': expected a mapping with a non-empty string 'name', found {_describe(item)}")
        unknown = set(item) - {"name", "unit"}
        if unknown:
            raise ModelFileError(f"{where}: key '{key}[{i}]': unknown keys {found_repr(sorted(unknown))} "
                                 "(allowed: name, unit)")
        unit = item.get("unit", "")
        if unit is None:
            unit = ""
        if not isinstance(unit, str):
            raise ModelFileError(f"{where}: key '{key}[{i}].unit': expected a string, found {_describe(unit)}")
        out.append(Signal(item["name"], unit))
    names = [s.name for s in out]
    if len(set(names)) != len(names):
        raise ModelFileError(f"{where}: key '{key}': names must be unique, found {found_repr(names)}")
    return out


def _parameters(where: str, value: Any) -> list[Parameter]:
    if not isinstance(value, list):
        raise ModelFileError(f"{where}: key 'parameters': expected a list of mappings, found {_describe(value)}")
    out = []
    for i, item in enumerate(value):
        k = f"parameters[{i}]"
        if not isinstance(item, dict):
            raise ModelFileError(f"{where}: key '{k}': expected a mapping {{name, value, std, min, max, fixed}}, found {_describe(item)}")
        unknown = set(item) - PARAMETER_KEYS
        if unknown:
            raise ModelFileError(f"{where}: key '{k}': unknown keys {found_repr(sorted(unknown))} "
                                 f"(allowed: {sorted(PARAMETER_KEYS)})")
        if not isinstance(item.get("name"), str):
            raise ModelFileError(f"{where}: key '{k}.name': expected a string, found {_describe(item.get('name'))}")

        def num(field: str, default: float | None, allow_inf: bool) -> float | None:
            x = item.get(field, default)
            return None if x is None else _number(where, f"{k}.{field}", x, allow_inf)

        if "value" not in item:
            raise ModelFileError(f"{where}: key '{k}.value': missing (expected a number)")
        p = Parameter(
            name=item["name"],
            value=num("value", None, False),
            std=num("std", None, True),
            min=num("min", -math.inf, True),
            max=num("max", math.inf, True),
            fixed=item.get("fixed", False),
        )
        if not isinstance(p.fixed, bool):
            raise ModelFileError(f"{where}: key '{k}.fixed': expected true or false, found {_describe(p.fixed)}")
        if p.std is not None and p.std < 0:
            raise ModelFileError(f"{where}: key '{k}.std': expected a number >= 0, found {p.std}")
        if not p.min <= p.value <= p.max:
            raise ModelFileError(f"{where}: key '{k}.value': expected within [min, max] = [{p.min}, {p.max}], found {p.value}")
        out.append(p)
    return out


def model_from_dict(doc: Any, where: str = "model") -> StateSpaceModel:
    """Validate a parsed model document and build the model (raises ModelFileError)."""
    if not isinstance(doc, dict):
        raise ModelFileError(f"{where}: expected a YAML mapping at the top level, found {_describe(doc)}")
    unknown = sorted(set(map(str, doc)) - ALLOWED)
    if unknown:
        raise ModelFileError(f"{where}: unknown top-level keys {found_repr(unknown)}; put extra data under 'extra' "
                             f"or 'provenance' (allowed: {sorted(ALLOWED)})")
    for key in REQUIRED:
        if key not in doc:
            raise ModelFileError(f"{where}: key '{key}': missing (required keys: {list(REQUIRED)})")
    if doc["format"] != FORMAT:
        raise ModelFileError(f"{where}: key 'format': expected '{FORMAT}', found {found_repr(doc['format'])}")
    if not isinstance(doc["name"], str) or not doc["name"]:
        raise ModelFileError(f"{where}: key 'name': expected a non-empty string, found {_describe(doc['name'])}")
    domain = doc["domain"]
    if domain not in ("discrete", "continuous"):
        raise ModelFileError(f"{where}: key 'domain': expected 'discrete' or 'continuous', found {found_repr(domain)}")
    Ts = doc.get("Ts")
    if domain == "discrete":
        try:
            Ts = check_sample_time(Ts)
        except Refusal as exc:
            raise ModelFileError(f"{where}: key 'Ts': {exc}") from None
    elif Ts is not None:
        raise ModelFileError(f"{where}: key 'Ts': a continuous model has no sample time (omit it or set null), "
                             f"found {found_repr(Ts)}")
    inputs = _signals(where, "inputs", doc["inputs"])
    outputs = _signals(where, "outputs", doc["outputs"])
    m, p = len(inputs), len(outputs)
    _bounded(where, "inputs", m, MAX_INPUTS, "inputs")
    _bounded(where, "outputs", p, MAX_OUTPUTS, "outputs")
    if isinstance(doc["A"], (list, tuple)):   # before any matrix is converted: the bound is about time
        _bounded(where, "A", len(doc["A"]), MAX_STATES, "states (rows of A)")
    A = _matrix(where, "A", doc["A"], None, None)
    n = A.shape[0]
    if A.shape != (n, n) or n == 0:
        raise ModelFileError(f"{where}: key 'A': expected a square n x n matrix with n >= 1, found {A.shape[0]} x {A.shape[1]}")
    if p == 0:
        raise ModelFileError(f"{where}: key 'outputs': expected at least one output, found none")
    B = _matrix(where, "B", doc["B"] if m else [[] for _ in range(n)], n, m)
    C = _matrix(where, "C", doc["C"], p, n)
    D = _matrix(where, "D", doc["D"] if m else [[] for _ in range(p)], p, m)

    def opt(key: str, rows: int | None, cols: int | None) -> np.ndarray | None:
        return None if doc.get(key) is None else _matrix(where, key, doc[key], rows, cols)

    K = opt("K", n, p)
    NV = opt("noise_variance", p, p)
    if (K is None) != (NV is None):
        missing = "noise_variance" if NV is None else "K"
        raise ModelFileError(f"{where}: key '{missing}': the innovations form needs both K ({n} x {p}) and noise_variance ({p} x {p})")
    G = opt("G", n, None)
    g = G.shape[1] if G is not None else n
    Q = opt("Q", g, g)
    R = opt("R", p, p)
    Nc = opt("N", g, p)
    if (Q is None) != (R is None):
        missing = "R" if R is None else "Q"
        raise ModelFileError(f"{where}: key '{missing}': the process/measurement form needs both Q ({g} x {g}) and R ({p} x {p})")
    if K is None and Q is None:
        raise ModelFileError(f"{where}: key 'K'/'Q': no noise description; give K ({n} x {p}) with noise_variance ({p} x {p}), or Q ({g} x {g}) with R ({p} x {p})")
    if (G is not None or Nc is not None) and Q is None:
        raise ModelFileError(f"{where}: key '{'G' if G is not None else 'N'}': only meaningful with Q and R")
    for key, M in (("noise_variance", NV), ("Q", Q), ("R", R)):
        if M is not None:
            check_covariance(where, key, M)
    if Q is not None:
        joint = np.block([[Q, Nc if Nc is not None else np.zeros((g, p))],
                          [(Nc if Nc is not None else np.zeros((g, p))).T, R]])
        check_covariance(where, "N", joint)
    x0 = None if doc.get("x0") is None else _vector(where, "x0", doc["x0"], n)
    P0 = opt("P0", n, n)
    if P0 is not None:
        check_covariance(where, "P0", P0)
    params = _parameters(where, doc["parameters"]) if doc.get("parameters") is not None else []
    for key in ("polynomial", "provenance", "extra"):
        if doc.get(key) is not None and not isinstance(doc[key], dict):
            raise ModelFileError(f"{where}: key '{key}': expected a mapping, found {_describe(doc[key])}")
    return StateSpaceModel(
        A=A, B=B, C=C, D=D, Ts=Ts, K=K, noise_variance=NV, Q=Q, R=R, N=Nc, G=G, x0=x0, P0=P0,
        inputs=inputs, outputs=outputs, name=doc["name"], parameters=params,
        polynomial=doc.get("polynomial"), provenance=dict(doc.get("provenance") or {}),
        extra=dict(doc.get("extra") or {}),
    )


def load_model(path: str | os.PathLike) -> StateSpaceModel:
    """Load and validate a model file; errors name the file and the key."""
    where = f"model file {os.fspath(path)}"
    try:
        doc = load_yaml_file(path, "model file")
    except YamlFileError as exc:
        raise ModelFileError(str(exc)) from None
    return model_from_dict(doc, where)


def _plain(value: Any) -> Any:
    """numpy scalars/arrays and tuples -> plain Python for YAML."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def model_to_dict(model: StateSpaceModel) -> dict[str, Any]:
    """The v1 document of ``model`` (validated on the way out)."""
    doc: dict[str, Any] = {
        "format": FORMAT,
        "name": model.name,
        "domain": model.domain,
        "Ts": model.Ts,
        "inputs": [{"name": s.name, "unit": s.unit} for s in model.inputs],
        "outputs": [{"name": s.name, "unit": s.unit} for s in model.outputs],
        "A": model.A, "B": model.B, "C": model.C, "D": model.D,
    }
    for key in ("K", "noise_variance", "Q", "R", "N", "G", "x0", "P0"):
        if getattr(model, key) is not None:
            doc[key] = getattr(model, key)
    if model.parameters:
        doc["parameters"] = [
            {"name": q.name, "value": q.value, "std": q.std, "min": q.min, "max": q.max, "fixed": q.fixed}
            for q in model.parameters
        ]
    if model.polynomial is not None:
        doc["polynomial"] = model.polynomial
    doc["provenance"] = model.provenance
    if model.extra:
        doc["extra"] = model.extra
    if doc["Ts"] is None:
        del doc["Ts"]
    doc = _plain(doc)
    model_from_dict(doc, f"model '{model.name}'")
    return doc


class _Dumper(yaml.SafeDumper):
    """Writes numeric rows in flow style: ``[1.0, 2.0]``; floats round-trip exactly."""


def _represent_list(dumper: yaml.SafeDumper, data: list) -> yaml.Node:
    flow = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_Dumper.add_representer(list, _represent_list)


def dump_model(model: StateSpaceModel) -> str:
    """The YAML text of ``model``."""
    return yaml.dump(model_to_dict(model), Dumper=_Dumper, sort_keys=False, width=120)


def save_model(model: StateSpaceModel, path: str | os.PathLike) -> None:
    """Validate and write ``model`` to ``path`` (parent folders are created)."""
    text = dump_model(model)
    folder = os.path.dirname(os.fspath(path))
    if folder:
        os.makedirs(folder, exist_ok=True)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text)
