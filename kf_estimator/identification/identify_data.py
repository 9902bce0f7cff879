"""The records of an ``identify`` run: read, checked, decimated, split and detrended as the options say."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..data.bag_reader import read_bag
from ..data.channels import parse_channel
from ..data.csv_reader import read_csv
from ..data.dataset import IOData
from ..data.errors import DataError
from ..data.preprocess import check_finite, decimate, detrend
from ..data.sources import is_recording
from .identify_options import IdentifyOptions, Progress


@dataclass
class Records:
    """Estimation experiments, the validation record, and how they were made.

    ``est`` is the estimation experiments stacked in time (names, units, Ts; the residual
    and coherence analysis), ``experiments`` the records themselves.
    """

    experiments: list[IOData]
    val: IOData | None
    inputs: list[str]
    outputs: list[str]
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def est(self) -> IOData:
        """The estimation experiments stacked in time (the first one when there is one)."""
        if len(self.experiments) == 1:
            return self.experiments[0]
        first = self.experiments[0]
        return IOData(u=np.vstack([d.u for d in self.experiments]), y=np.vstack([d.y for d in self.experiments]),
                      Ts=first.Ts, input_names=first.input_names, output_names=first.output_names,
                      input_units=first.input_units, output_units=first.output_units, t0=first.t0,
                      name=" + ".join(d.name for d in self.experiments), source=first.source, meta=first.meta)

    def data_arg(self) -> IOData | list[IOData]:
        """What the estimators take: one record, or the list of experiments."""
        return self.experiments[0] if len(self.experiments) == 1 else list(self.experiments)


def read_record(path: str, inputs: Sequence[str], outputs: Sequence[str], ts: float | None,
                time_column: str | None) -> IOData:
    """One record from a bag folder or a CSV file (DataError when neither)."""
    p = Path(path)
    if not p.exists():
        raise DataError(f"data '{p}': no such file or folder "
                        "(expected a rosbag2 folder, a ROS 1 bag, an mcap file or a .csv file)")
    if is_recording(p):
        if time_column:
            raise DataError(f"data '{p}': --time-column is for CSV files; a bag is stamped by its headers")
        return read_bag(p, inputs, outputs, ts=ts)
    if p.suffix.lower() == ".csv" or p.is_file():
        for ch in list(inputs) + list(outputs):
            if ":" in ch and ch.startswith("/"):
                raise DataError(f"data '{p}' is a CSV file: channels are column names, found the bag channel {ch!r}")
        return read_csv(p, inputs, outputs, ts=ts, time_column=time_column)
    raise DataError(f"data '{p}': expected a rosbag2 folder, a ROS 1 bag, an mcap file or a .csv file")


def _check_channels(opts: IdentifyOptions) -> None:
    if not opts.outputs:
        raise DataError("no --output channel given (at least one is needed)")
    if opts.validation_data and opts.split:
        raise DataError("give either --validation-data or --split, not both")
    for ch in opts.inputs + opts.outputs:
        if ch.startswith("/"):
            parse_channel(ch)


def _read_estimation(opts: IdentifyOptions, say: Progress) -> list[IOData]:
    records: list[IOData] = []
    for path in opts.data:
        say(f"reading {path}")
        rec = check_finite(read_record(path, opts.inputs, opts.outputs, opts.ts, opts.time_column))
        say(f"{rec.N} samples, Ts = {rec.Ts:g} s, {rec.m} input(s), {rec.p} output(s)")
        if records and not np.isclose(rec.Ts, records[0].Ts, rtol=1e-6):
            raise DataError(f"data '{path}' has Ts = {rec.Ts:g} s but '{opts.data[0]}' has {records[0].Ts:g} s "
                            "(give --ts)")
        records.append(rec)
    return records


def _read_validation(opts: IdentifyOptions, Ts: float, say: Progress) -> IOData | None:
    """The --validation-data record on the estimation data's grid (a bag is resampled at ``Ts`` s)."""
    if not opts.validation_data:
        return None
    say(f"reading {opts.validation_data}")
    bag = is_recording(Path(opts.validation_data))
    val = check_finite(read_record(opts.validation_data, opts.inputs, opts.outputs,
                                   opts.ts if opts.ts else (Ts if bag else None), opts.time_column))
    if not np.isclose(val.Ts, Ts, rtol=1e-6):
        raise DataError(f"validation data '{opts.validation_data}' has Ts = {val.Ts:g} s but the estimation "
                        f"data has {Ts:g} s (give --ts)")
    return val


def load_records(opts: IdentifyOptions, say: Progress) -> Records:
    """Read, check, decimate, split and detrend the data as the options say."""
    _check_channels(opts)
    records = _read_estimation(opts, say)
    val = _read_validation(opts, records[0].Ts, say)
    if opts.decimate > 1:
        say(f"decimating by {opts.decimate} (anti-alias filter)")
        records = [decimate(d, opts.decimate) for d in records]
        val = decimate(val, opts.decimate) if val is not None else None
    if opts.split:
        if len(records) > 1:
            raise DataError("--split needs one --data record; with several, give --validation-data")
        est, val = records[0].split(opts.split)
        if min(est.N, val.N) < 2:
            raise DataError(f"--split {opts.split} leaves {est.N} estimation and {val.N} validation samples")
        records = [est]
    info = {"source": [d.source for d in records] if len(records) > 1 else records[0].source,
            "validation_source": val.source if val is not None else None,
            "split": opts.split, "decimate": opts.decimate, "detrend": bool(opts.detrend),
            "Ts": records[0].Ts, "N_estimation": sum(d.N for d in records),
            "N_validation": val.N if val is not None else 0, "t0": records[0].t0,
            "meta": {k: v for k, v in records[0].meta.items() if k != "decimated_by"}}
    if opts.detrend:
        stacked = Records(records, None, [], []).est
        offsets = (stacked.u.mean(axis=0).tolist(), stacked.y.mean(axis=0).tolist())
        records = [detrend(d, offsets=offsets) for d in records]
        val = detrend(val, offsets=offsets) if val is not None else None
        info["input_offset"], info["output_offset"] = offsets
    return Records(experiments=records, val=val, inputs=list(opts.inputs), outputs=list(opts.outputs), info=info)
