"""Soak: hours of 1 kHz data replayed as fast as possible through kalman_node and pf_node (issue 8).

``python bench/soak.py [--seconds 3600] [--nodes kalman pf] [--particles 200] [--out bench/out/soak.json]``

Each node runs in its own process, side by side (this script re-invokes itself per node), with the feeder of
:mod:`test/soak_run.py` on an isolated ROS domain (localhost discovery). Reported per node:
messages sent / received / processed / late / rejected / lost, steps and predictions received,
RSS after warm-up (10 % of the data) and at the end (growth = "constant memory" check),
diagnostics statuses that were not OK, resets, NIS mean against its band, wall time.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))


def one(node: str, seconds: float, particles: int, out: Path) -> int:
    """Run one node's soak in this process and write its JSON."""
    from soak_run import soak

    t_last = [time.monotonic()]

    def progress(k: int, total: int, res: object) -> None:
        if time.monotonic() - t_last[0] > 30:
            t_last[0] = time.monotonic()
            print(f"[soak {node}] {k}/{total} steps, RSS {res.rss_trace[-1][1]:.1f} MiB", file=sys.stderr, flush=True)

    res = soak(node, data_seconds=seconds, particles=particles, progress=progress)
    out.write_text(json.dumps(res.as_dict(), indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3600.0, help="seconds of 1 kHz data per node")
    ap.add_argument("--nodes", nargs="+", default=["kalman", "pf"], choices=("kalman", "pf"))
    ap.add_argument("--particles", type=int, default=200, help="pf_node particles")
    ap.add_argument("--out", type=Path, default=REPO / "bench/out/soak.json")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        return one(args.one, args.seconds, args.particles, args.out)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    procs, parts = {}, {}
    for i, node in enumerate(args.nodes):   # one process per node, run side by side
        parts[node] = args.out.with_name(f"{args.out.stem}_{node}.json")
        env["ROS_DOMAIN_ID"] = str(150 + (os.getpid() + i) % 60)
        procs[node] = subprocess.Popen([sys.executable, __file__, "--one", node, "--seconds", str(args.seconds),
                                        "--particles", str(args.particles), "--out", str(parts[node])], env=env)
    results = {}
    for node, proc in procs.items():
        if proc.wait() != 0:
            print(f"soak: {node}_node run failed (exit {proc.returncode})", file=sys.stderr)
            return 1
        results[node] = json.loads(parts[node].read_text())
    args.out.write_text(json.dumps(results, indent=1))
    keys = ("data_seconds", "sent", "received", "processed", "late", "rejected", "lost", "steps",
            "predictions_received", "diagnostics_received", "diagnostics_not_ok", "diagnostics_not_ok_other",
            "resets", "nis_mean", "rss_after_warmup_mb", "rss_end_mb", "rss_growth_mb", "wall_s", "messages_per_s")
    print("key".ljust(24) + "".join(f"{n + '_node':>16}" for n in results))
    for k in keys:
        row = []
        for r in results.values():
            v = r[k]
            row.append(f"{v:>16.6g}" if isinstance(v, float) else f"{v:>16}")
        print(k.ljust(24) + "".join(row))
    for n, r in results.items():
        if r["diagnostics_messages"]:
            print(f"{n}_node diagnostics not ok: {r['diagnostics_messages'][:3]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
