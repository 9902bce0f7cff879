"""What a demo simulator returns: the recorded I/O data plus the truth behind it."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..data.dataset import IOData


@dataclass
class Simulation:
    """One simulated experiment.

    data   the record as the sensors saw it (inputs (N, m), noisy outputs (N, p), Ts, t0)
    x      (N, n) true states at the sample instants
    truth  noise-free signals (N,) or (N, k) by name, e.g. ``"y"`` (N, p), ``"reference"``
    """

    data: IOData
    x: np.ndarray
    truth: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def t(self) -> np.ndarray:
        """Sample times (N,) in seconds from the start of the experiment."""
        return self.data.Ts * np.arange(self.data.N)

    @property
    def u(self) -> np.ndarray:
        """Recorded inputs (N, m)."""
        return self.data.u

    @property
    def y(self) -> np.ndarray:
        """Measured (noisy) outputs (N, p)."""
        return self.data.y
