"""``demo``: the main job - both seeds end to end, from the bags in ``bags/`` to fit tables and plots.

Steps (each a separate process where the story says so; progress on stderr)::

    bags      check the demo bags (share/kf_estimator/bags or <repo>/bags; regenerated with
              make_demo_bags into <results>/bags when missing); --quick: the first seconds
              of each, cut into <results>/quick_bags
    identify  seed 000 (robot arm): ss order 7 continuous and discrete (N4SID horizons
              15 39 39), BJ [5 3 3 5 1] (as state space), the robot_arm_flexible grey box and
              a batch ARMAX (initialises the recursive ARMAX node); seed 001 (UAV): the
              uav_lateral grey box on PRBS 1 + 2 with coherence, order sweep and 500 Monte-Carlo
              models; one ``identify`` process each, two at a time -> <results>/models/*.yaml,
              <results>/identification/<name>/ (report)  [--skip-identification: earlier models]
    replay    the robot-arm validation bag, bag_player --rate 0 -> each estimator node (kalman,
              ekf, ukf, pf with 1000 particles, armax_rls) at correction_every 1 and 10 ->
              bag_recorder; player, node and recorder are separate processes; two lanes, each
              in its own ROS domain  [--skip-nodes]
    fits      read the recorded bags (rosbags): MATLAB fit % per filter and rate, next to the
              offline core (kf_estimator.estimators.multirate.run) on the same bag
    uav       the seed-001 Kalman study (:mod:`kf_estimator.demo.uav_kalman`, core only)
    report    PNG plots (:mod:`kf_estimator.demo.plots`); summary <results>/summary.md and
              <results>/results.json (:mod:`kf_estimator.demo.summary`)

Exit status: 0 when every step succeeded, 1 when one failed (its name and the tail of its
log are printed), 2 for a bad command line. Logs of every process: <results>/logs/.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from ..errors import KfEstimatorError
from ..share import share_path
from . import plots, summary
from .fits import step_fits, step_uav
from .identify_step import shipped_models, step_bags, step_identify
from .job import PROG, REPO, Job, StepFailed
from .replay_step import step_replay


def default_results() -> Path:
    """<repo>/results when running from a source tree (setup.py next to the package), else ./results."""
    return REPO / "results" if (REPO / "setup.py").is_file() else Path.cwd() / "results"


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[2:]))
    ap.add_argument("--results", type=Path, default=default_results(), metavar="DIR",
                    help="folder for models, reports, recorded bags, plots and summary.md "
                         "(default: <repo>/results in a source tree, else ./results)")
    ap.add_argument("--quick", action="store_true",
                    help="shortened run: the first seconds of each bag, fewer Monte-Carlo models (for the test)")
    ap.add_argument("--skip-identification", action="store_true",
                    help="use the models of an earlier run in DIR/models (else the shipped config/models)")
    ap.add_argument("--skip-nodes", action="store_true",
                    help="no node replays (the seed-000 table then has the offline core's fits only)")
    ap.add_argument("--parallel", type=int, default=2, metavar="N",
                    help="identify runs at a time (default 2, one per core)")
    ap.add_argument("--replay-parallel", type=int, default=2, metavar="N",
                    help="node replay lanes at a time, each in its own ROS domain with its own recorder "
                         "(default 2: a replay mostly waits on its processes, so two lanes keep two cores busy)")
    args = ap.parse_args(list(argv))
    results = args.results.resolve()
    shipped = share_path("config").resolve()
    if results == shipped or shipped in results.parents or results in shipped.parents:
        ap.error(f"--results {args.results}: must not be or contain the shipped config folder {shipped}")
    if args.parallel < 1 or args.replay_parallel < 1:
        ap.error("--parallel and --replay-parallel must be >= 1")
    args.results = results
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``demo``; the exit status."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    job = Job(results=args.results, quick=args.quick)
    job.results.mkdir(parents=True, exist_ok=True)
    steps: list[tuple[str, Callable[[], Any]]] = [("bags", lambda: step_bags(job))]
    if args.skip_identification:
        steps.append(("models", lambda: shipped_models(job)))
    else:
        steps.append(("identify", lambda: step_identify(job, args.parallel)))
    recorded: dict = {}
    if not args.skip_nodes:
        steps.append(("replay", lambda: step_replay(job, args.replay_parallel)))
    steps.append(("fits", lambda: recorded.update(step_fits(job))))
    steps.append(("uav", lambda: step_uav(job)))
    steps.append(("report", lambda: plots.write_all(job, recorded)))
    printed: list[str] = []
    steps.append(("summary", lambda: (summary.write_summary(job), printed.append(summary.printed_report(job)))))
    job.say(f"main job{' (quick)' if job.quick else ''}: results in {job.results}")
    for i, (name, fn) in enumerate(steps, 1):
        job.say(f"step {i}/{len(steps)}: {name}")
        t0 = time.monotonic()
        try:
            fn()
        except StepFailed as exc:
            job.say(f"FAILED step '{exc.step}': {exc}")
            return 1
        except KfEstimatorError as exc:  # a bad bag or model file: named with its step; a bug keeps its traceback
            job.say(f"FAILED step '{name}': {type(exc).__name__}: {exc}")
            return 1
        job.timings[name] = time.monotonic() - t0
        job.say(f"step {name}: done in {job.timings[name]:.1f} s")
    print(printed[0])
    job.say(f"main job done in {time.monotonic() - job.started:.1f} s; summary: {job.results / 'summary.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

