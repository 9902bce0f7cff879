"""Read a uniformly sampled input/output record from a CSV file (header row first).

Each channel is a column named in the header. The sample time is given (``ts``, seconds)
or taken from a time column (median spacing; the spacing must be uniform within 1 %).
Empty cells become NaN (found later by :func:`kf_estimator.data.preprocess.check_finite`).

Bounds, each refused with one :class:`DataError` line: files over :data:`MAX_CSV_BYTES` bytes
(about ten million numeric cells), lines over :data:`MAX_LINE_CHARS` characters, fields over the
:mod:`csv` module's field size limit; text must be UTF-8 (a leading BOM is dropped), and the header
must name each column once.
"""
from __future__ import annotations

import codecs
import csv
import os
from collections import Counter
from pathlib import Path
from typing import IO, Iterator, Sequence

import numpy as np

from ..found import found_repr
from .dataset import IOData, check_channel_lists
from .errors import DataError

#: relative spread of the time-column spacing accepted as "uniform"
UNIFORM_TOLERANCE = 0.01
#: largest CSV file read, in bytes (the values are held as Python floats while reading)
MAX_CSV_BYTES = 256 * 2**20
#: longest line read, in characters (a file without line breaks is not read whole into memory)
MAX_LINE_CHARS = 2**20
#: column names shown in a message listing the header
_SHOWN_COLUMNS = 20


def _float(text: str, path: Path, line: int, column: str) -> float:
    text = text.strip()
    if text == "" or text.lower() in ("nan", "na", "null"):
        return float("nan")
    try:
        return float(text)
    except ValueError:
        raise DataError(f"CSV '{path}': line {line}, column '{column}': expected a number, "
                        f"found {found_repr(text)}") from None


def _columns_text(header: Sequence[str]) -> str:
    """The header as ``a, b, c`` for messages, bounded in length."""
    shown = [h if len(h) <= 40 else h[:37] + "..." for h in header[:_SHOWN_COLUMNS]]
    more = f", ... ({len(header)} columns)" if len(header) > _SHOWN_COLUMNS else ""
    return ", ".join(shown) + more


def _lines(fh: IO[str], path: Path) -> Iterator[str]:
    """The lines of ``fh``, each read with a bounded length."""
    number = 0
    while True:
        line = fh.readline(MAX_LINE_CHARS + 1)
        if not line:
            return
        number += 1
        if len(line) > MAX_LINE_CHARS:
            raise DataError(f"CSV '{path}': line {number} is longer than {MAX_LINE_CHARS} characters "
                            "(is this a CSV file?)")
        yield line


def _rows(path: Path) -> Iterator[tuple[int, list[str]]]:
    """(line number, fields) of every row of CSV ``path``, header first, within the bounds."""
    if not path.is_file():
        raise DataError(f"CSV '{path}': no such file" if not path.exists() else f"CSV '{path}': not a file")
    size = path.stat().st_size
    if size > MAX_CSV_BYTES:
        raise DataError(f"CSV '{path}': {size} bytes, over the bound of {MAX_CSV_BYTES} bytes "
                        "(cut the record or decimate it first)")
    with path.open(newline="", encoding="utf-8-sig") as fh:
        reader = csv.reader(_lines(fh, path))
        try:
            for row in reader:
                yield reader.line_num, row
        except csv.Error as exc:   # a NUL byte, a field over csv.field_size_limit(), a bad quote
            raise DataError(f"CSV '{path}': line {max(reader.line_num, 1)}: {exc}") from None
        except UnicodeDecodeError:
            raise DataError(f"CSV '{path}': not UTF-8 text ({_first_bad_byte(path)})") from None


def _first_bad_byte(path: Path) -> str:
    """Where the first byte that is not UTF-8 sits in ``path`` (read in chunks: memory stays bounded)."""
    decoder, newline = codecs.getincrementaldecoder("utf-8")(), b"\n"
    lines = 1
    with path.open("rb") as fh:
        while chunk := fh.read(2**20):
            try:
                decoder.decode(chunk)
            except UnicodeDecodeError as exc:
                start = max(exc.start, 0)
                return f"byte 0x{exc.object[start]:02x} on line {lines + exc.object.count(newline, 0, start)}"
            lines += chunk.count(newline)
    return "a truncated character at the end"


def _header(path: Path, rows: Iterator[tuple[int, list[str]]]) -> list[str]:
    """The column names of the header row; DataError when empty or a name repeats."""
    _, header = next(rows, (0, []))
    if not header:
        raise DataError(f"CSV '{path}': the file is empty (expected a header row of column names)")
    header = [h.strip() for h in header]
    twice = sorted(c for c, k in Counter(header).items() if k > 1)
    if twice:
        raise DataError(f"CSV '{path}': the header names column{'s' if len(twice) > 1 else ''} "
                        f"{_columns_text([repr(c) for c in twice])} more than once (columns: {_columns_text(header)})")
    return header


def read_csv(
    path: str | os.PathLike,
    inputs: Sequence[str],
    outputs: Sequence[str],
    ts: float | None = None,
    time_column: str | None = None,
) -> IOData:
    """The record with columns ``inputs`` (N, m) and ``outputs`` (N, p) of CSV ``path``.

    ``ts`` is the sample time in seconds; without it ``time_column`` (seconds) gives it.
    A missing column raises DataError listing the columns that exist; so does a column given
    twice (as input and output, or twice in one list).
    """
    path = Path(path)
    check_channel_lists(inputs, outputs, f"CSV '{path}'")
    rows = _rows(path)
    header = _header(path, rows)
    if not outputs:
        raise DataError(f"CSV '{path}': no output column given (columns: {_columns_text(header)})")
    wanted = list(inputs) + list(outputs) + ([time_column] if time_column else [])
    missing = [c for c in wanted if c not in header]
    if missing:
        raise DataError(
            f"CSV '{path}': no column {', '.join(found_repr(c, 40) for c in missing[:5])} "
            f"(columns: {_columns_text(header)})"
        )
    index = {c: header.index(c) for c in wanted}
    table: list[list[float]] = []
    for line, row in rows:
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise DataError(f"CSV '{path}': line {line} has {len(row)} fields, the header has {len(header)}")
        table.append([_float(row[index[c]], path, line, c) for c in wanted])
    if not table:
        raise DataError(f"CSV '{path}': no data rows below the header")
    values = np.array(table, dtype=float)
    m, p = len(inputs), len(outputs)
    if ts is None:
        if time_column is None:
            raise DataError(
                f"CSV '{path}': the sample time is unknown: give ts (seconds) or a time column "
                f"(columns: {_columns_text(header)})"
            )
        ts = _sample_time(values[:, m + p], path, time_column)
    t0 = float(values[0, m + p]) if time_column else 0.0
    return IOData(
        u=values[:, :m], y=values[:, m:m + p], Ts=float(ts),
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
