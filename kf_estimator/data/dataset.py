"""Uniformly sampled input/output records: what identification and offline filtering consume."""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..found import found_repr
from .errors import DataError


def check_channel_lists(inputs: Sequence[str], outputs: Sequence[str], where: str) -> None:
    """Refuse a channel (column or ``TOPIC:FIELD``) given twice, as input and output or within one list.

    ``where`` (e.g. ``"CSV 'x.csv'"``) starts the message. An estimator fed its own output as an
    input would learn a trivial model, so this is an error, not a warning.
    """
    inputs, outputs = [str(c).strip() for c in inputs], [str(c).strip() for c in outputs]
    both = sorted(set(inputs) & set(outputs))
    if both:
        raise DataError(f"{where}: channel {found_repr(both[0])} is given as both an input and an output "
                        "(a channel can be one or the other)")
    for kind, names in (("input", inputs), ("output", outputs)):
        twice = sorted(c for c, k in Counter(names).items() if k > 1)
        if twice:
            raise DataError(f"{where}: {kind} channel {found_repr(twice[0])} is given more than once")


@dataclass
class IOData:
    """One experiment on a uniform grid (MATLAB's iddata).

    u (N, m) inputs, y (N, p) outputs, sampled every ``Ts`` seconds starting at ``t0``
    (seconds; for bags the header stamp of the first sample). Names and units per channel.
    """

    u: np.ndarray
    y: np.ndarray
    Ts: float
    input_names: list[str] = field(default_factory=list)
    output_names: list[str] = field(default_factory=list)
    input_units: list[str] = field(default_factory=list)
    output_units: list[str] = field(default_factory=list)
    t0: float = 0.0
    name: str = "data"
    source: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.u = np.asarray(self.u, dtype=float).reshape(len(self.u), -1) if len(self.u) else np.zeros((len(self.y), 0))
        self.y = np.asarray(self.y, dtype=float).reshape(len(self.y), -1)
        if self.u.shape[0] != self.y.shape[0]:
            raise ValueError(
                f"data '{self.name}': inputs have {self.u.shape[0]} samples but outputs have {self.y.shape[0]}"
            )
        if not (np.isfinite(self.Ts) and self.Ts > 0):
            raise ValueError(f"data '{self.name}': sample time must be > 0 seconds, found {self.Ts!r}")
        self.input_names = list(self.input_names) or [f"u{i + 1}" for i in range(self.m)]
        self.output_names = list(self.output_names) or [f"y{i + 1}" for i in range(self.p)]
        self.input_units = list(self.input_units) or [""] * self.m
        self.output_units = list(self.output_units) or [""] * self.p

    @property
    def N(self) -> int:
        """Number of samples."""
        return int(self.y.shape[0])

    @property
    def m(self) -> int:
        """Number of inputs."""
        return int(self.u.shape[1])

    @property
    def p(self) -> int:
        """Number of outputs."""
        return int(self.y.shape[1])

    @property
    def t(self) -> np.ndarray:
        """Sample times (N,) in seconds."""
        return self.t0 + self.Ts * np.arange(self.N)

    def segment(self, start: int, stop: int | None = None, name: str | None = None) -> "IOData":
        """Samples ``start:stop`` as a new record (t0 shifted accordingly)."""
        stop = self.N if stop is None else stop
        return IOData(
            u=self.u[start:stop], y=self.y[start:stop], Ts=self.Ts,
            input_names=self.input_names, output_names=self.output_names,
            input_units=self.input_units, output_units=self.output_units,
            t0=self.t0 + start * self.Ts, name=name or self.name, source=self.source, meta=dict(self.meta),
        )

    def split(self, fraction: float) -> tuple["IOData", "IOData"]:
        """(first ``fraction`` of the samples, the rest): estimation / validation."""
        if not 0.0 < fraction < 1.0:
            raise ValueError(f"split fraction must be in (0, 1), found {fraction}")
        cut = int(round(self.N * fraction))
        return self.segment(0, cut, f"{self.name} (estimation)"), self.segment(cut, None, f"{self.name} (validation)")
