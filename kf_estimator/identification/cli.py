"""``identify``: recorded data -> identified model file + validation report (console script).

Reads a rosbag2 folder (sqlite3 or mcap) or a CSV file, identifies a model (black-box
state space, ARX/ARMAX/OE/BJ, or a grey-box structure), validates it (MATLAB ``compare`` fits
for simulation, 1-step and k-step prediction; residual tests; coherence; stability), prints
a fit table, and optionally writes the model (kf_estimator/model/v1 YAML) and a report
folder with PNG figures and ``summary.json``.

Bad input gives one line ``identify: error: ...`` on stderr and exit code 2.
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from contextlib import nullcontext
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .. import __version__
from ..data.bag_reader import list_topics, read_bag
from ..data.channels import ChannelError, parse_channel
from ..data.csv_reader import read_csv
from ..data.dataset import IOData
from ..data.errors import DataError
from ..data.preprocess import check_excitation, check_finite, decimate, detrend
from ..model.model_file import ModelFileError, save_model
from ..model.statespace import Signal, StateSpaceModel
from . import metrics
from .errors import IdentificationError
from .result import IdentResult
from .validation import Comparison, ResidualAnalysis, coherence, compare, merge_comparisons, resid, stability

try:  # optional, as in ssest
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - depends on the environment
    threadpool_limits = None

#: errors a user can act on: printed as one line, exit code 2
USER_ERRORS = (DataError, IdentificationError, ModelFileError, ChannelError, ValueError, OSError)
METHODS = ("ss", "arx", "armax", "oe", "bj", "grey")
POLY_ORDERS = {"arx": "na nb nk", "armax": "na nb nc nk", "oe": "nb nf nk", "bj": "nb nc nd nf nk"}
#: seed 000's Box-Jenkins orders [nb nc nd nf nk]
BJ_SEED_ORDERS = (5, 3, 3, 5, 1)
DEFAULT_MONTE_CARLO = 500

EXAMPLES = """\
examples:
  # DaISy robot arm (CSV), state space of the best order 1..10, half for validation
  identify --data robot_arm.csv --input torque --output acceleration --ts 1 \\
           --split 0.5 --method ss --order 1:10 --report out/robot_arm --out robot_arm.yaml

  # seed 000 robot arm from the demo bags (5 ms): continuous order-7 model, horizons 15 39 39
  identify --data bags/robot_arm_estimation --validation-data bags/robot_arm_validation \\
           --input /robot_arm/motor_torque:wrench.torque.z \\
           --output /robot_arm/joint_states:velocity[0] \\
           --method ss --domain continuous --order 7 --horizon 15 39 39 --out linsys2.yaml
  # (a 0.5 ms recording would first be brought to 5 ms with --decimate 10, as seed 000 does)

  # seed 000 Box-Jenkins model (orders nb nc nd nf nk)
  identify --data bags/robot_arm_estimation --input /robot_arm/motor_torque:wrench.torque.z \\
           --output /robot_arm/joint_states:velocity[0] --method bj --orders 5 3 3 5 1

  # seed 000 grey box: the 5-state flexible arm with bounded physical parameters
  identify --data bags/robot_arm_estimation --validation-data bags/robot_arm_validation \\
           --input /robot_arm/motor_torque:wrench.torque.z \\
           --output /robot_arm/joint_states:velocity[0] --method grey --structure robot_arm_flexible

  # seed 001 UAV grey box with 500 Monte-Carlo models and the transfer-function order sweep
  identify --data bags/uav_prbs1 --data bags/uav_prbs2 --validation-data bags/uav_prbs3 \\
           --input /uav/setpoint:point.y --output /uav/position:point.y \\
           --output /uav/imu:linear_acceleration.y@world --method grey --structure uav_lateral \\
           --uncertainty --order-sweep --report out/uav --out uav_lateral.yaml

  # what is in a bag
  identify --data bags/uav_prbs1 --list-topics
"""


class Progress:
    """One-line progress messages on stderr with the elapsed time (silent with --quiet)."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.start = time.perf_counter()

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            print(f"[identify {time.perf_counter() - self.start:6.1f} s] {msg}", file=sys.stderr, flush=True)


def parse_order(text: str) -> list[int]:
    """``7`` -> [7]; ``1:10`` -> [1..10]; ``2,4,6`` -> [2, 4, 6] (MATLAB-like order spec)."""
    text = str(text).strip()
    try:
        if ":" in text:
            parts = [int(p) for p in text.split(":")]
            if len(parts) == 2:
                lo, hi, step = parts[0], parts[1], 1
            elif len(parts) == 3:
                lo, step, hi = parts
            else:
                raise ValueError
            out = list(range(lo, hi + 1, step)) if step > 0 else []
        else:
            out = [int(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an order like 7, 1:10 or 2,4,6, found {text!r}") from None
    if not out or any(o < 1 for o in out):
        raise argparse.ArgumentTypeError(f"orders must be integers >= 1, found {text!r}")
    return out


def _fraction(text: str) -> float:
    try:
        f = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1), found {text!r}") from None
    if not 0.0 < f < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1), found {text!r}")
    return f


def _positive(kind: type) -> Callable[[str], Any]:
    def conv(text: str) -> Any:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, found {text!r}") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, found {text!r}")
        return v
    return conv


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``identify`` (every option documented)."""
    ap = argparse.ArgumentParser(
        prog="identify",
        description="Identify a linear model from a rosbag2 folder or CSV file, validate it, and write "
                    "the kf_estimator model file and a report.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_argument_group("data")
    g.add_argument("--data", required=True, action="append", metavar="PATH",
                   help="estimation data: a rosbag2 folder (sqlite3 or mcap; a .db3/.mcap file inside one "
                        "also works) or a CSV file with a header row. Repeat for several experiments, "
                        "estimated jointly (grey and polynomial methods; seed 001 uses two PRBS records)")
    g.add_argument("--validation-data", metavar="PATH",
                   help="separate validation record (same channels) instead of --split")
    g.add_argument("--split", type=_fraction, metavar="F",
                   help="use the first fraction F of --data for estimation and the rest for validation "
                        "(e.g. 0.5); without --split and --validation-data only estimation fits are shown")
    g.add_argument("--input", action="append", default=[], metavar="CH",
                   help="input channel, repeatable. Bag: TOPIC:FIELD[@world], e.g. "
                        "/robot_arm/motor_torque:wrench.torque.z; CSV: a column name, e.g. torque")
    g.add_argument("--output", action="append", default=[], metavar="CH",
                   help="output channel, repeatable (at least one). Bag: e.g. /robot_arm/joint_states:velocity[0], "
                        "/uav/position:point.y, /uav/imu:linear_acceleration.y@world (body vector rotated "
                        "to the world frame by the message's orientation); CSV: a column name")
    g.add_argument("--ts", type=_positive(float), metavar="SECONDS",
                   help="sample time. Bag: period of the common grid the channels are aligned on (default: "
                        "median header-stamp spacing of the outputs; inputs are held, outputs interpolated; for "
                        "a slower rate use --decimate, which filters against aliasing). CSV: required unless "
                        "--time-column is given")
    g.add_argument("--time-column", metavar="NAME",
                   help="CSV only: column with the sample times in seconds (uniform spacing required)")
    g.add_argument("--decimate", type=_positive(int), default=1, metavar="N",
                   help="keep every N-th sample after an order-8 anti-alias filter (MATLAB idresamp(data,[1 N]))")
    g.add_argument("--detrend", action="store_true",
                   help="remove the estimation data's channel means (also from the validation data); the "
                        "means are stored in the model file under extra.input_offset / extra.output_offset")
    g.add_argument("--list-topics", action="store_true", help="print the topics of the bag --data and exit")

    g = ap.add_argument_group("model")
    g.add_argument("--method", choices=METHODS, default="ss",
                   help="ss: black-box state space (subspace + prediction-error refinement, MATLAB ssest); "
                        "arx/armax/oe/bj: SISO polynomial models (MATLAB arx/armax/oe/bj); grey: grey-box "
                        "structure (MATLAB greyest). Default: ss")
    g.add_argument("--domain", choices=("discrete", "continuous"), default="discrete",
                   help="ss only: identify a discrete (Ts = data Ts) or continuous-time model. Default: discrete")
    g.add_argument("--order", type=parse_order, default=None, metavar="SPEC",
                   help="ss only: model order 7, or a range 1:10 (the best order is chosen by AIC and "
                        "every order's criteria are reported). Default: 1:10")
    g.add_argument("--horizon", type=int, nargs=3, metavar=("R", "SY", "SU"),
                   help="ss only: subspace horizons (MATLAB N4Horizon), e.g. 15 39 39. Default: automatic")
    g.add_argument("--feedthrough", action="store_true", help="ss only: estimate the feedthrough D")
    g.add_argument("--initial-state", choices=("auto", "zero", "estimate"), default="auto",
                   help="ss only: initial state of the estimation record: estimated, zero, or auto (MATLAB's "
                        "'auto': estimated when it lowers the AIC, i.e. the record starts in motion). Default: auto")
    g.add_argument("--focus", choices=("auto", "prediction", "simulation"), default="auto",
                   help="ss only: what the prediction-error refinement minimises (MATLAB ssestOptions Focus): "
                        "one-step prediction errors, or simulation errors (K held at 0, then a separate noise "
                        "model); auto: the order and the focus are chosen by cross-validation on held-out parts "
                        "of the estimation data (simulation, 1-step and k-step fits). Default: auto")
    g.add_argument("--pem-budget", type=_positive(float), default=None, metavar="SECONDS",
                   help="ss only: wall-clock budget of each prediction-error search; when it is spent the best "
                        "parameters found are kept and the provenance says 'stopped at budget' (the model then "
                        "depends on the machine's load). Default: none, the search is bounded by iterations")
    g.add_argument("--no-pem", action="store_true",
                   help="ss only: keep the subspace estimate, skip the prediction-error refinement")
    g.add_argument("--orders", type=int, nargs="+", metavar="N",
                   help="polynomial orders in MATLAB convention: arx na nb nk; armax na nb nc nk; oe nb nf nk; "
                        f"bj nb nc nd nf nk (default for bj: the seed's {' '.join(map(str, BJ_SEED_ORDERS))})")
    g.add_argument("--structure", metavar="NAME",
                   help="grey only: registered structure (robot_arm_flexible, uav_lateral) or "
                        "package.module:function returning a GreyStructure")
    g.add_argument("--structure-option", action="append", metavar="KEY=VALUE",
                   help="grey only, repeatable: keyword option of the structure factory (value parsed as YAML), "
                        "e.g. --structure shared_tf --structure-option den_order=2 "
                        "--structure-option num_orders=[1,1] --structure-option Ts=0.05")
    g.add_argument("--name", help="model name in the model file (default: from the data and method)")

    g = ap.add_argument_group("validation and uncertainty")
    g.add_argument("--k-step", type=_positive(int), default=10, metavar="K",
                   help="horizon of the k-step-ahead prediction fit, in samples. Default: 10")
    g.add_argument("--max-lag", type=_positive(int), default=25, metavar="M",
                   help="largest lag of the residual correlation tests. Default: 25")
    g.add_argument("--uncertainty", action="store_true",
                   help="parameter table with std and Monte-Carlo models drawn from the parameter covariance "
                        "(Bode bands and pole-zero clouds in the report)")
    g.add_argument("--monte-carlo", type=_positive(int), metavar="N",
                   help=f"number of Monte-Carlo models (default {DEFAULT_MONTE_CARLO} with --uncertainty; "
                        "implies --uncertainty)")
    g.add_argument("--seed", type=int, default=0, help="random seed of the Monte-Carlo draws. Default: 0")
    g.add_argument("--order-sweep", action="store_true",
                   help="grey (uav-style): also fit shared-denominator transfer functions over numerator x "
                        "denominator orders and report the seed-001 FIT table (heat map in the report)")
    g.add_argument("--sweep-den", type=parse_order, metavar="SPEC",
                   help="denominator orders of --order-sweep, e.g. 1:4 (the seed's, default)")
    g.add_argument("--sweep-num", nargs="+", metavar="N,N",
                   help="numerator-order tuples of --order-sweep, one order per output, e.g. 0,0 0,1 0,2 0,3 "
                        "(the seed's, default for two outputs)")

    g = ap.add_argument_group("output")
    g.add_argument("--out", metavar="MODEL.yaml", help="write the identified model (kf_estimator/model/v1)")
    g.add_argument("--report", metavar="DIR", help="write PNG figures and summary.json into DIR")
    g.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    return ap


# -- data ------------------------------------------------------------------------------------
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


def _is_bag(path: Path) -> bool:
    return path.is_dir() or path.suffix in (".db3", ".mcap")


def read_record(path: str, inputs: Sequence[str], outputs: Sequence[str], ts: float | None,
                time_column: str | None) -> IOData:
    """One record from a bag folder or a CSV file (DataError when neither)."""
    p = Path(path)
    if not p.exists():
        raise DataError(f"data '{p}': no such file or folder (expected a rosbag2 folder or a .csv file)")
    if _is_bag(p):
        if time_column:
            raise DataError(f"data '{p}': --time-column is for CSV files; a bag is stamped by its headers")
        return read_bag(p, inputs, outputs, ts=ts)
    if p.suffix.lower() == ".csv" or p.is_file():
        for ch in list(inputs) + list(outputs):
            if ":" in ch and ch.startswith("/"):
                raise DataError(f"data '{p}' is a CSV file: channels are column names, found the bag channel {ch!r}")
        return read_csv(p, inputs, outputs, ts=ts, time_column=time_column)
    raise DataError(f"data '{p}': expected a rosbag2 folder or a .csv file")


def load_records(args: argparse.Namespace, say: Progress) -> Records:
    """Read, check, decimate, split and detrend the data as the options say."""
    if not args.output:
        raise DataError("no --output channel given (at least one is needed)")
    if args.validation_data and args.split:
        raise DataError("give either --validation-data or --split, not both")
    for ch in args.input + args.output:
        if ch.startswith("/"):
            parse_channel(ch)
    records = []
    for path in args.data:
        say(f"reading {path}")
        rec = check_finite(read_record(path, args.input, args.output, args.ts, args.time_column))
        say(f"{rec.N} samples, Ts = {rec.Ts:g} s, {rec.m} input(s), {rec.p} output(s)")
        if records and not np.isclose(rec.Ts, records[0].Ts, rtol=1e-6):
            raise DataError(f"data '{path}' has Ts = {rec.Ts:g} s but '{args.data[0]}' has {records[0].Ts:g} s "
                            "(give --ts)")
        records.append(rec)
    Ts = records[0].Ts
    val = None
    if args.validation_data:
        say(f"reading {args.validation_data}")
        is_bag = _is_bag(Path(args.validation_data))
        val = check_finite(read_record(args.validation_data, args.input, args.output,
                                       args.ts if args.ts else (Ts if is_bag else None), args.time_column))
        if not np.isclose(val.Ts, Ts, rtol=1e-6):
            raise DataError(f"validation data '{args.validation_data}' has Ts = {val.Ts:g} s but the estimation "
                            f"data has {Ts:g} s (give --ts)")
    if args.decimate > 1:
        say(f"decimating by {args.decimate} (anti-alias filter)")
        records = [decimate(d, args.decimate) for d in records]
        val = decimate(val, args.decimate) if val is not None else None
    if args.split:
        if len(records) > 1:
            raise DataError("--split needs one --data record; with several, give --validation-data")
        est, val = records[0].split(args.split)
        if min(est.N, val.N) < 2:
            raise DataError(f"--split {args.split} leaves {est.N} estimation and {val.N} validation samples")
        records = [est]
    info = {"source": [d.source for d in records] if len(records) > 1 else records[0].source,
            "validation_source": val.source if val is not None else None,
            "split": args.split, "decimate": args.decimate, "detrend": bool(args.detrend),
            "Ts": records[0].Ts, "N_estimation": sum(d.N for d in records),
            "N_validation": val.N if val is not None else 0, "t0": records[0].t0,
            "meta": {k: v for k, v in records[0].meta.items() if k != "decimated_by"}}
    if args.detrend:
        stacked = Records(records, None, [], []).est
        offsets = (stacked.u.mean(axis=0).tolist(), stacked.y.mean(axis=0).tolist())
        records = [detrend(d, offsets=offsets) for d in records]
        val = detrend(val, offsets=offsets) if val is not None else None
        info["input_offset"], info["output_offset"] = offsets
    return Records(experiments=records, val=val, inputs=list(args.input), outputs=list(args.output), info=info)


# -- estimation ------------------------------------------------------------------------------
def _poly_orders(args: argparse.Namespace) -> list[int]:
    if args.orders is not None:
        return list(args.orders)
    if args.method == "bj":
        return list(BJ_SEED_ORDERS)
    raise IdentificationError(f"--method {args.method} needs --orders {POLY_ORDERS[args.method]}")


def _precheck_polynomial(method: str, orders: list[int], data: IOData) -> None:
    """Order-too-high and excitation checks of a polynomial fit (the estimator does not do them)."""
    names = POLY_ORDERS[method].split()
    if len(orders) != len(names):
        raise IdentificationError(f"--orders for {method}: expected {len(names)} integers [{' '.join(names)}], "
                                  f"found {len(orders)}: {orders}")
    o = dict(zip(names, orders))
    d = sum(v for k, v in o.items() if k != "nk")
    lag = max([o.get(k, 0) for k in ("na", "nc", "nd", "nf")] + [o.get("nb", 0) + o.get("nk", 0)])
    if data.N < 2 * d + lag + 1:
        raise IdentificationError(f"{method} orders {orders} are too high for data '{data.name}': {d} parameters "
                                  f"need at least {2 * d + lag + 1} samples, the record has {data.N}")
    check_excitation(data, max(o.get("nb", 1) + o.get("nf", 0), 1))


def structure_options(items: Sequence[str] | None) -> dict[str, Any]:
    """``KEY=VALUE`` strings -> keyword options (values parsed as YAML: 2, [0, 2], 0.01, seed)."""
    import yaml

    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip().isidentifier():
            raise IdentificationError(f"--structure-option: expected KEY=VALUE (e.g. den_order=2), found {item!r}")
        try:
            out[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError:
            raise IdentificationError(f"--structure-option {key}: cannot parse the value {value!r}") from None
    return out


def _grey_structure(spec: str, data: Any, options: dict[str, Any]) -> Any:
    """The named structure with ``options``, given the estimation data (for an initial prefit)
    when its factory takes ``data`` and the user did not set it."""
    from .structures import get_structure

    def build(**kw: Any) -> Any:
        try:
            return get_structure(spec, **kw)
        except TypeError as err:
            text = str(err)
            if "argument" in text and ("required" in text or "unexpected keyword" in text):
                raise IdentificationError(f"grey structure {spec!r}: {text} (give options with "
                                          "--structure-option KEY=VALUE)") from None
            raise

    try:
        return build(**{"data": data, **options})
    except IdentificationError as err:
        if "unexpected keyword argument 'data'" not in str(err):
            raise
    return build(**options)


def estimate(args: argparse.Namespace, rec: Records, say: Progress) -> IdentResult:
    """Run the chosen identification method on the estimation record."""
    est = rec.est
    if args.method == "ss":
        from .ssest import ssest
        if len(rec.experiments) > 1:
            raise IdentificationError(f"--method ss takes one --data record, found {len(rec.experiments)}; "
                                      "use --validation-data for the others")
        orders = args.order or list(range(1, 11))
        return ssest(est, orders, domain=args.domain, horizons=tuple(args.horizon) if args.horizon else None,
                     feedthrough=args.feedthrough, initial_state=args.initial_state, pem=not args.no_pem,
                     progress=say, pem_budget=args.pem_budget, focus=args.focus)
    if args.method == "grey":
        from .greybox import greyest
        if not args.structure:
            raise IdentificationError("--method grey needs --structure NAME (robot_arm_flexible, uav_lateral) "
                                      "or package.module:function")
        for d in rec.experiments:
            check_excitation(d, 1)
        st = _grey_structure(args.structure, rec.data_arg(), structure_options(args.structure_option))
        return greyest(rec.data_arg(), st, progress=say)
    from .polynomial import estimate as poly_estimate
    orders = _poly_orders(args)
    for d in rec.experiments:
        _precheck_polynomial(args.method, orders, d)
    return poly_estimate(rec.data_arg(), args.method, orders, progress=say)


def chosen_order(args: argparse.Namespace, result: IdentResult) -> Any:
    """The order as the user knows it: the state order (ss, grey) or the order vector (polynomial)."""
    if args.method == "ss":
        return int(result.criteria.get("chosen_order", result.model.n))
    if args.method in POLY_ORDERS:
        return _poly_orders(args)
    return int(result.model.n)


def _named(model: StateSpaceModel, rec: Records) -> StateSpaceModel:
    """The model with the data's input/output names and units."""
    est = rec.est
    return model.with_changes(
        inputs=[Signal(n, u) for n, u in zip(est.input_names, est.input_units)],
        outputs=[Signal(n, u) for n, u in zip(est.output_names, est.output_units)])


# -- summary and printing --------------------------------------------------------------------
def _fits(c: Comparison | None) -> dict[str, list[float]] | None:
    if c is None:
        return None
    return {"simulation": c.fit_sim.tolist(), "prediction_1": c.fit_1.tolist(), f"prediction_{c.k}": c.fit_k.tolist(),
            "simulation_energy": metrics.fit_energy_percent(c.y, c.y_sim).tolist()}


def _resid_summary(r: ResidualAnalysis | None) -> dict[str, Any] | None:
    if r is None:
        return None
    return {"confidence": r.confidence, "max_lag": int(r.lags[-1]), "white": r.white.tolist(),
            "auto_outside": r.auto_outside.tolist(), "auto_bound": r.auto_bound,
            "independent": r.independent.tolist(), "cross_outside": r.cross_outside.tolist(),
            "cross_bound": r.cross_bound.tolist()}


def fit_table(names: Sequence[str], k: int, ce: Comparison, cv: Comparison | None) -> str:
    """The fit table (per output: estimation / validation fit of simulation, 1-step, k-step)."""
    w = max([len(n) for n in names] + [6])
    head = f"{'':{w}}  {'estimation fit [%]':^28}  {'validation fit [%]':^28}"
    cols = f"{'output':{w}}  " + "  ".join(f"{'sim':>8} {'1-step':>9} {f'{k}-step':>9}" for _ in range(2))
    lines = [head, cols]
    for i, n in enumerate(names):
        row = f"{n:{w}}  {ce.fit_sim[i]:8.2f} {ce.fit_1[i]:9.2f} {ce.fit_k[i]:9.2f}"
        row += (f"  {cv.fit_sim[i]:8.2f} {cv.fit_1[i]:9.2f} {cv.fit_k[i]:9.2f}" if cv is not None
                else f"  {'-':>8} {'-':>9} {'-':>9}")
        lines.append(row)
    return "\n".join(lines)


def _fpe_mse(result: IdentResult, est: IOData) -> tuple[float, list[float]]:
    e = result.residuals
    if e is None:
        raise IdentificationError("the identification result has no residuals")
    e = np.asarray(e, dtype=float).reshape(len(e), -1)
    fpe = result.model.provenance.get("fpe")
    if fpe is None:
        fpe = metrics.fpe(e, len(result.theta) if result.theta is not None else 0)
    return float(fpe), np.mean(e ** 2, axis=0).tolist()


def run(args: argparse.Namespace, say: Progress) -> dict[str, Any]:
    """The whole ``identify`` run; returns the summary (also written to --report DIR)."""
    if (args.uncertainty or args.monte_carlo) and args.method == "ss" and args.no_pem:
        raise IdentificationError("--uncertainty needs the parameter covariance of the prediction-error "
                                  "refinement: drop --no-pem")
    if args.order_sweep and args.method != "grey":
        raise IdentificationError("--order-sweep belongs to --method grey (the seed-001 transfer-function sweep)")
    rec = load_records(args, say)
    est, val = rec.est, rec.val
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = estimate(args, rec, say)
    notes = [str(w.message) for w in caught]
    for n in notes:
        say(f"warning: {n}")
    seconds = time.perf_counter() - t0
    model = _named(result.model, rec)
    k = int(args.k_step)
    say("validating (simulation, 1-step and k-step prediction)")
    ce = merge_comparisons([compare(model, d, k=k) for d in rec.experiments])
    cv = compare(model, val, k=k) if val is not None else None
    re_ = resid(model, est, max_lag=args.max_lag, e=result.residuals if result.residuals is not None
                and len(result.residuals) == est.N else None)
    rv = resid(model, val, max_lag=args.max_lag) if val is not None else None
    coh = coherence(est) if est.m else None
    stab = stability(model)
    fpe, mse = _fpe_mse(result, est)
    order = chosen_order(args, result)

    from .uncertainty import frequency_grid
    omega = frequency_grid(model, n=300, lowest=2 * np.pi / (est.N * est.Ts))
    extras: dict[str, Any] = {}
    if args.uncertainty or args.monte_carlo:
        extras["uncertainty"] = uncertainty_section(result, model, args, say, omega)
    if args.order_sweep:
        extras["order_sweep"] = order_sweep_section(rec, result, args, say)

    summary: dict[str, Any] = {
        "tool": "kf_estimator identify", "version": __version__,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "arguments": args.argv,
        "data": dict(rec.info, inputs=[{"channel": c, "name": n, "unit": u} for c, n, u in
                                       zip(rec.inputs, est.input_names, est.input_units)],
                     outputs=[{"channel": c, "name": n, "unit": u} for c, n, u in
                              zip(rec.outputs, est.output_names, est.output_units)]),
        "method": args.method, "domain": model.domain, "Ts": model.Ts, "order": order,
        "n_states": model.n, "estimation_seconds": seconds, "k_step": k,
        "orders_tried": result.criteria.get("orders"),
        "order_rule": result.criteria.get("order_rule"),
        "candidates": result.criteria.get("candidates") or None,
        "fit": {"estimation": _fits(ce), "validation": _fits(cv)},
        "outputs": [{"name": n, "unit": u,
                     "estimation": {key: v[i] for key, v in _fits(ce).items()},
                     "validation": ({key: v[i] for key, v in _fits(cv).items()} if cv is not None else None)}
                    for i, (n, u) in enumerate(zip(est.output_names, est.output_units))],
        "fpe": fpe, "mse": mse,
        "stable": stab.stable, "stability_margin": stab.margin,
        "poles": [[float(z.real), float(z.imag)] for z in stab.poles],
        "residuals": {"estimation": _resid_summary(re_), "validation": _resid_summary(rv)},
        "coherence": ({"nperseg": coh.nperseg, "mean": np.mean(coh.gamma2, axis=0).tolist()}
                      if coh is not None else None),
        "parameters": [{"name": q.name, "value": q.value, "std": q.std} for q in model.parameters] or None,
        "warnings": notes + list(model.provenance.get("warnings", [])),
        **{key: {k: v for k, v in sec.items() if not k.startswith("_")} for key, sec in extras.items()},
    }
    model = model.with_changes(name=args.name or _default_name(args, rec), provenance=_provenance(
        model, summary, args))
    if rec.info.get("input_offset") is not None:
        model = model.with_changes(extra=dict(model.extra, input_offset=rec.info["input_offset"],
                                              output_offset=rec.info["output_offset"]))
    if args.out:
        save_model(model, args.out)
        summary["model_file"] = str(args.out)
        say(f"model written to {args.out}")
    if args.report:
        from .report import write_summary
        say(f"writing the report to {args.report}")
        summary["figures"] = write_figures(args.report, rec, model, result, ce, cv, re_, rv, coh, extras, order,
                                           omega)
        write_summary(summary, args.report)
    if summary["candidates"]:
        from .candidates import format_candidates
        print(format_candidates(result.criteria))
    print_summary(summary, ce, cv, est.output_names, k, stab)
    return summary


def _default_name(args: argparse.Namespace, rec: Records) -> str:
    stem = Path(args.data[0]).stem or "data"
    return f"{stem}_{args.method}"


def _provenance(model: StateSpaceModel, summary: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    prov = dict(model.provenance)
    detail = prov.pop("method", None)
    prov.update({
        "method": {"ss": "ssest", "grey": "greyest"}.get(args.method, args.method),
        "method_detail": detail, "structure": args.structure if args.method == "grey" else None,
        "data": summary["data"]["source"], "validation_data": summary["data"]["validation_source"],
        "split": args.split, "channels": {"inputs": [c["channel"] for c in summary["data"]["inputs"]],
                                          "outputs": [c["channel"] for c in summary["data"]["outputs"]]},
        "decimate": args.decimate, "detrend": bool(args.detrend), "order": summary["order"],
        "fit_percent": summary["fit"], "fpe": summary["fpe"], "mse": summary["mse"],
        "stable": summary["stable"], "created": summary["created"],
        "tool": "kf_estimator identify", "tool_version": __version__,
    })
    return {k: v for k, v in prov.items() if v is not None}


def print_summary(summary: dict[str, Any], ce: Comparison, cv: Comparison | None, names: Sequence[str],
                  k: int, stab: Any) -> None:
    """Print the fit table and the one-line figures to stdout."""
    dom = f"{summary['domain']}" + (f", Ts = {summary['Ts']:g} s" if summary["Ts"] else "")
    print(f"method {summary['method']}, order {summary['order']} ({dom}), "
          f"{summary['n_states']} states, identified in {summary['estimation_seconds']:.1f} s")
    print(fit_table(names, k, ce, cv))
    radius = "max |pole|" if stab.domain == "discrete" else "max Re(pole)"
    value = 1.0 - stab.margin if stab.domain == "discrete" else -stab.margin
    print(f"FPE {summary['fpe']:.6g}   MSE {', '.join(f'{v:.6g}' for v in summary['mse'])}   "
          f"{'stable' if stab.stable else 'UNSTABLE'} ({radius} {value:.6g})")
    for which in ("estimation", "validation"):
        r = summary["residuals"][which]
        if r:
            print(f"residuals ({which}): autocorrelation lags outside the {100 * r['confidence']:g} % bound "
                  f"{r['auto_outside']} of {r['max_lag']}; cross-correlation {r['cross_outside']} of "
                  f"{2 * r['max_lag'] + 1}")
    unc = summary.get("uncertainty")
    if unc:
        print(f"parameters (std from the estimation; {unc['n_models']} Monte-Carlo models, "
              f"{100 * unc['stable_fraction']:.1f} % stable):")
        for row in unc["parameters"]:
            flag = "" if row["significant"] else f"  (std > {unc['significant_std_percent']:g} %: not significant)"
            print(f"  {row['name']:>12} = {row['value']: .6g} +- {row['std']:.3g}  ({row['std_percent']:.3g} %){flag}")
    sweep = summary.get("order_sweep")
    if sweep:
        print("order sweep (seed-001 FIT % per output; rows: denominator order, columns: numerator orders)")
        print("      " + "".join(f"{','.join(map(str, t)):>18}" for t in sweep["num_orders"]))
        for d in sweep["den_orders"]:
            cells = []
            for t in sweep["num_orders"]:
                r = next(r for r in sweep["rows"] if r["den_order"] == d and list(r["num_orders"]) == list(t))
                cells.append(" ".join(f"{v:7.2f}" if abs(v) < 1e4 else f"{v:7.0e}" for v in r["fit_energy_percent"])
                             if r["status"] == "ok"
                             else ("N/A" if r["status"] == "n/a" else "failed"))
            print(f"{d:>5} " + "".join(f"{c:>18}" for c in cells))
    if summary.get("model_file"):
        print(f"model: {summary['model_file']}")


# -- uncertainty, sweep and figures ------------------------------------------------------------
def uncertainty_section(result: IdentResult, model: StateSpaceModel, args: argparse.Namespace,
                        say: Progress, omega: np.ndarray) -> dict[str, Any]:
    """Parameter table, Monte-Carlo models, their pole/zero cloud and Bode band
    (:mod:`kf_estimator.identification.uncertainty`). Keys starting with '_' hold arrays for
    the figures and are not written to summary.json."""
    from . import uncertainty as unc

    n = int(args.monte_carlo or DEFAULT_MONTE_CARLO)
    say(f"Monte-Carlo: {n} models from the parameter covariance (seed {args.seed})")
    try:
        table = unc.parameter_table(result)
        models = [m.with_changes(inputs=model.inputs, outputs=model.outputs)
                  for m in unc.monte_carlo(result, n, seed=args.seed)]
    except IdentificationError as err:
        raise IdentificationError(f"--uncertainty: {err}") from None
    cloud = unc.pole_zero_cloud(models)
    band = unc.bode_band(models, omega, percentiles=(2.5, 50.0, 97.5), nominal=model)
    stab = [stability(m).stable for m in models]
    pole_std = np.std(cloud.poles, axis=0) if len(cloud.poles) else np.zeros(0)
    return {
        "n_models": n, "seed": args.seed, "parameters": table,
        "significant_std_percent": unc.SIGNIFICANT_STD_PERCENT,
        "stable_fraction": float(np.mean(stab)),
        "pole_std": [[float(z.real), float(z.imag)] for z in pole_std],
        "bode_band_percentiles": list(band.percentiles),
        "_cloud": cloud, "_band": band,
    }


def sweep_orders(p: int, den: Sequence[int] | None, num: Sequence[str] | None) -> tuple[list[int], list[tuple[int, ...]]]:
    """Denominator orders and numerator-order tuples of the sweep (defaults: seed 001's for 2 outputs)."""
    from .order_sweep import SEED_DEN_ORDERS, SEED_NUM_ORDERS

    dens = list(den) if den else list(SEED_DEN_ORDERS)
    if num:
        try:
            nums = [tuple(int(v) for v in item.split(",")) for item in num]
        except ValueError:
            raise IdentificationError(f"--sweep-num: expected tuples like 0,2 (one order per output), found {num}") from None
    elif p == len(SEED_NUM_ORDERS[0]):
        nums = [tuple(t) for t in SEED_NUM_ORDERS]
    else:
        nums = [(k,) * p for k in range(4)]
    for t in nums:
        if len(t) != p:
            raise IdentificationError(f"--sweep-num: {','.join(map(str, t))} has {len(t)} orders, the data has {p} outputs")
    return dens, nums


def order_sweep_section(rec: Records, result: IdentResult, args: argparse.Namespace, say: Progress) -> dict[str, Any]:
    """The seed-001 numerator x denominator sweep (:mod:`kf_estimator.identification.order_sweep`)."""
    from .order_sweep import order_sweep

    dens, nums = sweep_orders(rec.est.p, args.sweep_den, args.sweep_num)
    weighting = result.criteria.get("weighting")
    say(f"order sweep: denominators {dens} x numerators {[list(t) for t in nums]}")
    rows = order_sweep(rec.data_arg(), dens, nums,
                       output_covariance=None if weighting is None else np.asarray(weighting, dtype=float),
                       progress=say)
    table = np.full((len(dens), len(nums), rec.est.p), np.nan)
    for r in rows:
        if r["status"] == "ok":
            table[dens.index(r["den_order"]), nums.index(tuple(r["num_orders"]))] = r["fit_energy_percent"]
    best = [r for r in rows if r["status"] == "ok"]
    best = max(best, key=lambda r: float(np.mean(r["fit_energy_percent"]))) if best else None
    return {"den_orders": dens, "num_orders": [list(t) for t in nums], "fit": "fit_energy_percent (seed 001 FIT)",
            "rows": [{k: v for k, v in r.items() if k != "theta"} for r in rows],
            "best": None if best is None else {"den_order": best["den_order"], "num_orders": best["num_orders"],
                                               "fit_energy_percent": best["fit_energy_percent"]},
            "_table": table}


def write_figures(folder: str, rec: Records, model: StateSpaceModel, result: IdentResult, ce: Comparison,
                  cv: Comparison | None, re_: ResidualAnalysis, rv: ResidualAnalysis | None, coh: Any,
                  extras: dict[str, Any], order: Any, omega: np.ndarray) -> list[str]:
    """All PNGs of the report; returns their file names."""
    from . import report
    from . import uncertainty as unc

    out = Path(folder)
    est = rec.est
    names, units = est.output_names, est.output_units
    paths = [report.plot_compare(ce, names, units, out / "compare_estimation.png")]
    if cv is not None:
        paths.append(report.plot_compare(cv, names, units, out / "compare_validation.png"))
    paths.append(report.plot_residuals(re_, names, est.input_names, out / "residuals_estimation.png",
                                       "(estimation data)"))
    if rv is not None:
        paths.append(report.plot_residuals(rv, names, est.input_names, out / "residuals_validation.png",
                                           "(validation data)"))
    if coh is not None:
        paths.append(report.plot_coherence(coh, names, est.input_names, est.input_units, out / "coherence.png"))
    rows = result.criteria.get("orders")
    if rows and len(rows) > 1:
        numeric = [{k: v for k, v in r.items() if k in ("order", "hankel_sv", "loss", "aic", "fpe")} for r in rows]
        paths.append(report.plot_order_selection(numeric, order if isinstance(order, int) else None,
                                                 out / "order_selection.png"))
    if est.m:
        u = extras.get("uncertainty", {})
        band = u.get("_band") or unc.bode_band([model], omega, percentiles=(50.0,), nominal=model)
        has_band = "_band" in u
        paths.append(report.plot_bode(
            band.omega, band.nominal_magnitude, band.nominal_phase_deg,
            band.magnitude[[0, -1]] if has_band else None, band.phase_deg[[0, -1]] if has_band else None,
            u.get("n_models", 0), names, est.input_names, out / "bode.png"))
        nominal = unc.pole_zero_cloud([model])
        cloud = u.get("_cloud")
        zeros = [nominal.zeros.get((i, 0), [np.zeros(0)])[0] for i in range(model.p)]
        zero_cloud = [np.concatenate(cloud.zeros.get((i, 0), [np.zeros(0)])) for i in range(model.p)] if cloud else None
        paths.append(report.plot_pole_zero(nominal.poles[0], zeros, model.is_discrete, out / "pole_zero.png",
                                           cloud.poles if cloud else None, zero_cloud, names))
    sweep = extras.get("order_sweep")
    if sweep is not None:
        cols = [",".join(map(str, t)) for t in sweep["num_orders"]]
        paths.append(report.plot_order_sweep(sweep["_table"], [str(d) for d in sweep["den_orders"]], cols,
                                             names, out / "order_sweep.png", value="seed-001 FIT [%]"))
    return [p.name for p in paths]


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return text or type(err).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Console-script entry point; returns the exit code (0 ok, 2 bad input)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    say = Progress(args.quiet)
    try:
        if args.list_topics:
            for path in args.data:
                if not _is_bag(Path(path)):
                    raise DataError(f"--list-topics: '{path}' is not a rosbag2 folder")
                for t in list_topics(path):
                    print(f"{t.name}  {t.msgtype}  {t.count} messages")
            return 0
        # single-threaded BLAS for the whole run: the matrices are thin, and threads only contend
        # with the other processes of a loaded machine (the demo runs two identify at a time)
        with threadpool_limits(1, user_api="blas") if threadpool_limits else nullcontext():
            run(args, say)
    except USER_ERRORS as err:
        print(f"identify: error: {_one_line(err)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
