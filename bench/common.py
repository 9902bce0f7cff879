"""What every benchmark shares: paths, the machine's state, timing helpers, the arithmetic floor.

Every figure the suite reports is a ratio or a comparison measured in the same run on the
same data (the machines are shared and noisy); absolute times are only shown next to a
peer's. Times are in seconds unless a key says ``_us`` (microseconds).
"""
from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "bench" / "out"
MODEL_FILE = REPO / "config" / "models" / "seed000_linsys2.yaml"
#: the measured data sets (``KF_DAISY_DIR`` replaces the shared folder: the same bench on another folder
#: whose README has the same table)
DAISY = Path(os.environ.get("KF_DAISY_DIR", REPO.parent / "shared" / "data" / "daisy"))
BAGS = REPO / "bags"


def version(dist: str) -> str | None:
    """Installed version of the distribution ``dist`` (None if absent)."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def load_average() -> list[float]:
    """1, 5 and 15 minute load averages of the machine."""
    return [round(x, 2) for x in os.getloadavg()]


def machine() -> dict:
    """Where and when the run happened (load average, cores, versions of us and the peers)."""
    return {
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "python": sys.version.split()[0], "platform": platform.platform(),
        "cpus": os.cpu_count(), "load_average": load_average(),
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "versions": {d: version(d) for d in ("kf_estimator", "numpy", "scipy", "control", "filterpy", "pykalman",
                                             "sippy-unipi", "nfoursid", "rosbags", "ros-rclpy")},
    }


def step_times(step: Callable[[int], object], T: int) -> np.ndarray:
    """Wall time (s) of each call ``step(k)``, k = 0..T-1 (perf_counter_ns, timer cost subtracted)."""
    clock = time.perf_counter_ns
    out = np.empty(T, dtype=np.int64)
    for k in range(T):
        t0 = clock()
        step(k)
        out[k] = clock() - t0
    return np.maximum(out - timer_cost_ns(), 0) * 1e-9


_TIMER_NS: list[int] = []


def timer_cost_ns() -> int:
    """Median cost (ns) of one perf_counter_ns pair around an empty call (measured once)."""
    if not _TIMER_NS:
        clock = time.perf_counter_ns

        def noop(k: int) -> None:
            return None

        d = []
        for k in range(20000):
            t0 = clock()
            noop(k)
            d.append(clock() - t0)
        _TIMER_NS.append(int(statistics.median(d)))
    return _TIMER_NS[0]


def median_of(fn: Callable[[], float], repeats: int) -> tuple[float, list[float]]:
    """(median, all values) of ``repeats`` calls of ``fn`` returning a number."""
    vals = [float(fn()) for _ in range(repeats)]
    return float(statistics.median(vals)), vals


def peak_flops(size: int = 384, repeats: int = 7) -> float:
    """Measured double-precision rate (flop/s) of one BLAS dgemm of ``size`` (the machine's
    arithmetic peak as numpy sees it, single-threaded when OPENBLAS_NUM_THREADS=1)."""
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((size, size)), rng.standard_normal((size, size))
    a @ b
    best = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best.append(time.perf_counter() - t0)
    return 2.0 * size ** 3 / min(best)


def fmt(x: float | None, digits: int = 3) -> str:
    """A number for the markdown tables ('-' for None / NaN)."""
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    ax = abs(x)
    if ax >= 1000:
        return f"{x:,.0f}"
    if ax >= 100:
        return f"{x:.0f}"
    if ax >= 10:
        return f"{x:.1f}"
    return f"{x:.{digits}g}"


def table(header: list[str], rows: list[list[object]]) -> str:
    """A markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)
