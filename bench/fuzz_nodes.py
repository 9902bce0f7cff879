"""Fuzzed messages, 10,000 per input and per output topic, into every estimator node (issue 8).

``python bench/fuzz_nodes.py [--per-topic 10000] [--nodes kalman ekf ukf pf armax_rls] [--out bench/out/fuzz_nodes.json]``

The checks of ``test/test_fuzz_messages.py`` (:func:`run_fuzz`: exact accounting by reason,
/diagnostics equal to it, one prediction per step, garbage from a foreign node on every output
topic and /diagnostics leaving the node's counters unchanged, exact recovery) at 10,000 messages
per topic, each node on its own rclpy Context in this process (isolated ROS domain, localhost
discovery). Prints per node: messages sent per topic, counts per fault kind, the node's
accounting and the wall time.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))
os.environ.setdefault("ROS_DOMAIN_ID", str(120 + os.getpid() % 60))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


def main(argv: list[str] | None = None) -> int:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from test_fuzz_messages import NODES, run_fuzz

    names = {cls.NODE_NAME.removesuffix("_node"): (cls, params) for cls, params in NODES}
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-topic", type=int, default=10_000)
    ap.add_argument("--nodes", nargs="+", default=list(names), choices=list(names))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "bench/out/fuzz_nodes.json")
    args = ap.parse_args(argv)
    results = {}
    for name in args.nodes:
        cls, params = names[name]
        ctx = Context()
        rclpy.init(context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        t0 = time.monotonic()
        try:
            log, diag, per_output = run_fuzz(ctx, ex, cls, params, args.per_topic, seed=args.seed)
        except AssertionError as exc:   # a broken guarantee is a result, reported
            results[name] = {"failed": str(exc).splitlines()[0] if str(exc) else "assertion failed"}
            print(f"{cls.NODE_NAME}: FAILED {results[name]['failed']}", flush=True)
            continue
        finally:
            ex.shutdown(timeout_sec=1.0)
            rclpy.shutdown(context=ctx)
        keys = ("received", "processed", "late", "rejected", "rejected_non_finite", "rejected_missing_field",
                "rejected_bad_stamp", "rejected_bad_length", "superseded", "time_jumps", "resets", "steps",
                "divergence_resets", "callback_errors")
        results[name] = {"sent_torque": log.sent_u, "sent_joints": log.sent_y, "sent_per_output_topic": per_output,
                         "variants": log.variants,
                         "node": {k: diag.get(k) for k in keys}, "wall_s": round(time.monotonic() - t0, 1)}
        print(f"{cls.NODE_NAME}: sent {log.sent_u} torque + {log.sent_y} joint-state messages, {per_output} per output topic in "
              f"{results[name]['wall_s']} s; faults {dict(sorted(log.variants.items()))}; node "
              + " ".join(f"{k}={v}" for k, v in results[name]["node"].items()), flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))
    return 1 if any("failed" in r for r in results.values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
