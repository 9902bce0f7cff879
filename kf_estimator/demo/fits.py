"""Steps 4 and 5 of the main job: the seed-000 fit table (recorded node outputs next to the
offline core on the same bag) and the seed-001 Kalman study."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..data.bag_reader import read_bag, read_series
from ..estimators.factory import build_estimator
from ..estimators.guard import NISGuard
from ..estimators.multirate import run
from ..identification.metrics import fit_percent
from ..model.model_file import load_model
from . import uav_kalman
from .job import CORRECTION_EVERY, SPEED, SPEED_NAME, TORQUE, Job, StepFailed
from .replay_step import FilterSpec, Replay, filter_specs


@dataclass
class Recorded:
    """A replay's recorded series on the measured stamps: t (s from the bag start), measured y,
    predicted y, innovation (NaN when not corrected) and innovation std."""

    t: np.ndarray
    y: np.ndarray
    y_pred: np.ndarray
    innovation: np.ndarray
    innovation_std: np.ndarray
    steps_ahead: np.ndarray


def read_replay(job: Job, r: Replay) -> Recorded:
    """The recorded node outputs matched by header stamp to the measured output of the validation bag."""
    measured = read_series(job.bags["robot_arm_validation"], [SPEED])[0]
    base = f"/{r.name}"
    pred, innov, std = read_series(r.bag, [f"{base}/predicted/{SPEED_NAME}:velocity[0]",
                                           f"{base}/innovation/{SPEED_NAME}:velocity[0]",
                                           f"{base}/innovation_std/{SPEED_NAME}:velocity[0]"])
    common, i_m, i_p = np.intersect1d(measured.t_ns, pred.t_ns, return_indices=True)
    if len(common) != len(measured.t_ns) or len(pred.t_ns) != len(measured.t_ns):
        raise StepFailed("fits", f"{r.spec.node} (every {r.every}): {len(pred.t_ns)} predictions recorded in "
                                 f"{r.bag}, {len(common)} of them on the {len(measured.t_ns)} measured stamps "
                                 "(expected one per measurement)")
    e = np.full(len(common), np.nan)
    _c, i_c, i_e = np.intersect1d(common, innov.t_ns, return_indices=True)
    e[i_c] = innov.values[i_e]
    _c, i_c2, i_s = np.intersect1d(common, std.t_ns, return_indices=True)
    s = np.full(len(common), np.nan)
    s[i_c2] = std.values[i_s]
    k = np.arange(len(common))
    return Recorded(t=(common - measured.t_ns[0]) * 1e-9, y=measured.values[i_m], y_pred=pred.values[i_p],
                    innovation=e, innovation_std=s, steps_ahead=np.where(k == 0, 0, (k - 1) % r.every + 1))


def core_trace(job: Job, spec: FilterSpec, every: int, data: Any) -> Any:
    """The offline core run of ``spec`` on ``data`` (:func:`kf_estimator.estimators.multirate.run`)
    with the NIS divergence guard the nodes run, so the node and core columns are one computation."""
    model = load_model(job.models[spec.model])
    estimator = build_estimator(spec.kind, model, spec.period, **spec.options)
    return run(estimator, data.u, data.y, correction_every=every, guard=NISGuard())


def _from_trace(data: Any, trace: Any, every: int) -> Recorded:
    return Recorded(t=data.t - data.t0, y=data.y[:, 0], y_pred=trace.y_pred[:, 0],
                    innovation=trace.innovation[:, 0], innovation_std=np.sqrt(np.clip(trace.S_diag[:, 0], 0, None)),
                    steps_ahead=np.where(trace.steps_ahead == 0, every, trace.steps_ahead))


def step_fits(job: Job) -> dict[tuple[str, int], Recorded]:
    """The seed-000 table: MATLAB fit % of the published predictions per filter and rate, from the
    recorded bags (nodes) and from the offline core on the same bag (the cross-check)."""
    data = read_bag(job.bags["robot_arm_validation"], [TORQUE], [SPEED])
    recorded: dict[tuple[str, int], Recorded] = {}
    for spec in filter_specs(job):
        row: dict[str, Any] = {"key": spec.key, "label": spec.label, "node": spec.node, "model": spec.model,
                               "replayed": spec.replay}
        for every in CORRECTION_EVERY:
            core = _from_trace(data, core_trace(job, spec, every, data), every)
            row[f"core_{every}"] = float(fit_percent(core.y, core.y_pred)[0])
            rec = core
            replay = job.replays.get((spec.key, every))
            if replay is not None:
                rec = read_replay(job, replay)
                row[f"fit_{every}"] = float(fit_percent(rec.y, rec.y_pred)[0])
                row[f"samples_{every}"] = int(len(rec.y))
            if every > 1:
                far = rec.steps_ahead == every
                row[f"fit_{every}_only"] = float(fit_percent(rec.y[far], rec.y_pred[far])[0])
            recorded[(spec.key, every)] = rec
        job.table.append(row)
    return recorded


def seed000_table(rows: Sequence[dict[str, Any]]) -> str:
    """The printed seed-000 table (markdown): node fits from the recorded bags, core fits offline."""
    lines = ["| filter (node, model) | 1-step fit % | 10-step fit % (correct every 10) | "
             "fit % of the 10-step-ahead samples | core 1-step % | core 10-step % |",
             "|---|---:|---:|---:|---:|---:|"]

    def f(x: Any) -> str:
        return "-" if x is None else f"{x:.2f}"

    for r in rows:
        where = r["node"] if r.get("replayed") else "offline core only"
        lines.append(f"| {r['label']} ({where}, {r['model']}) | {f(r.get('fit_1'))} | {f(r.get('fit_10'))} | "
                     f"{f(r.get('fit_10_only'))} | {f(r.get('core_1'))} | {f(r.get('core_10'))} |")
    return "\n".join(lines)



def step_uav(job: Job) -> None:
    """The seed-001 Kalman study on the identified uav_lateral model."""
    model = load_model(job.models["seed001_uav_lateral"])
    job.uav = uav_kalman.study(
        model, job.bags["uav_prbs3"], [job.bags["uav_prbs1"], job.bags["uav_prbs2"]],
        initial_count=uav_kalman.INITIAL_COUNT, progress=lambda m: job.say(f"uav: {m}"))

