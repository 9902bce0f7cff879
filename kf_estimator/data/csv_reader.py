"""Read a uniformly sampled input/output record from a CSV file (header row first).

Each channel is a column named in the header. The sample time is given (``ts``, seconds)
or taken from a time column (median spacing; the spacing must be uniform within 1 %).
Empty cells become NaN (found later by :func:`kf_estimator.data.preprocess.check_finite`).
"""
from __future__ import annotations

import csv
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence, TextIO

import numpy as np

from .dataset import IOData
from .errors import DataError

#: relative spread of the time-column spacing accepted as "uniform"
UNIFORM_TOLERANCE = 0.01


def _float(text: str, path: Path, line: int, column: str) -> float:
    text = text.strip()
    if text == "" or text.lower() in ("nan", "na", "null"):
        return float("nan")
    try:
        return float(text)
    except ValueError:
        raise DataError(f"CSV '{path}': line {line}, column '{column}': expected a number, found {text!r}") from None


@contextmanager
def _opened(path: Path) -> Iterator[TextIO]:
    """``path`` open for reading as UTF-8 text; a file that cannot be read raises DataError naming it."""
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            yield fh
    except OSError as err:
        raise DataError(f"CSV '{path}': cannot be read ({err.strerror or err})") from None
    except UnicodeDecodeError as err:
        raise DataError(f"CSV '{path}': not UTF-8 text ({err.reason} at byte {err.start})") from None


def csv_columns(path: str | os.PathLike) -> list[str]:
    """The column names in the header row of ``path``."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"CSV '{path}': no such file")
    with _opened(path) as fh:
        header = next(csv.reader(fh), None)
    if not header:
        raise DataError(f"CSV '{path}': the file is empty (expected a header row of column names)")
    return [h.strip() for h in header]


def read_csv(
    path: str | os.PathLike,
    inputs: Sequence[str],
    outputs: Sequence[str],
    ts: float | None = None,
    time_column: str | None = None,
) -> IOData:
    """The record with columns ``inputs`` (N, m) and ``outputs`` (N, p) of CSV ``path``.

    ``ts`` is the sample time in seconds; without it ``time_column`` (seconds) gives it.
    A missing column raises DataError listing the columns that exist.
    """
    path = Path(path)
    header = csv_columns(path)
    if not outputs:
        raise DataError(f"CSV '{path}': no output column given (columns: {', '.join(header)})")
    wanted = list(inputs) + list(outputs) + ([time_column] if time_column else [])
    missing = [c for c in wanted if c not in header]
    if missing:
        raise DataError(
            f"CSV '{path}': no column {', '.join(repr(c) for c in missing)} (columns: {', '.join(header)})"
        )
    index = {c: header.index(c) for c in wanted}
    rows: list[list[float]] = []
    with _opened(path) as fh:
        reader = csv.reader(fh)
        next(reader)
        for line, row in enumerate(reader, start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            if len(row) != len(header):
                raise DataError(
                    f"CSV '{path}': line {line} has {len(row)} fields, the header has {len(header)}"
                )
            rows.append([_float(row[index[c]], path, line, c) for c in wanted])
    if not rows:
        raise DataError(f"CSV '{path}': no data rows below the header")
    table = np.array(rows, dtype=float)
    m, p = len(inputs), len(outputs)
    if ts is None:
        if time_column is None:
            raise DataError(
                f"CSV '{path}': the sample time is unknown: give ts (seconds) or a time column "
                f"(columns: {', '.join(header)})"
            )
        ts = _sample_time(table[:, m + p], path, time_column)
    t0 = float(table[0, m + p]) if time_column else 0.0
    return IOData(
        u=table[:, :m], y=table[:, m:m + p], Ts=float(ts),
        input_names=list(inputs), output_names=list(outputs),
        t0=t0 if np.isfinite(t0) else 0.0, name=path.stem, source=str(path),
    )


def _sample_time(t: np.ndarray, path: Path, column: str) -> float:
    """Median spacing of time column ``t`` (s); DataError unless increasing and uniform."""
    if len(t) < 2 or not np.all(np.isfinite(t)):
        raise DataError(f"CSV '{path}': time column '{column}' needs >= 2 finite values")
    dt = np.diff(t)
    ts = float(np.median(dt))
    if ts <= 0 or np.any(dt <= 0):
        raise DataError(f"CSV '{path}': time column '{column}' is not strictly increasing")
    spread = float(np.max(np.abs(dt - ts))) / ts
    if spread > UNIFORM_TOLERANCE:
        raise DataError(
            f"CSV '{path}': time column '{column}' is not uniformly sampled (spacing varies by "
            f"{100 * spread:.1f} % of the median {ts:g} s; resample it first or give ts)"
        )
    return ts
