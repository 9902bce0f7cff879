"""Run the benchmark suite; write bench/out/results.json, bench/out/results.md and bench/RESULTS.md.

``python bench/run_all.py [--only filters,nodes,replay,ident,memory] [--repeats N] [--filter-repeats N]``
(``bash bench/run.sh`` sets up .venv-bench and calls this). Not part of the test suite: it
never fails on a missed goal, it reports it (goals table at the top of results.md).

A complete run without errors replaces the generated tables of bench/RESULTS.md and keeps its
hand-written part, from the heading :data:`NOTES` on, below them (figures there are tied to the
commit they were measured at, and are updated by hand).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import traceback

from common import OUT, REPO, fmt, load_average, machine, table

SECTIONS = ("filters", "ident", "replay", "nodes", "memory")
#: the heading of RESULTS.md's hand-written part, kept by a complete run
NOTES = "## Notes on the measured figures"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=",".join(SECTIONS), help=f"comma-separated subset of {','.join(SECTIONS)}")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats of the node runs (median)")
    ap.add_argument("--filter-repeats", type=int, default=5,
                    help="interleaved runs of every filter (the fastest run's median is reported)")
    args = ap.parse_args(argv)
    only = [s for s in args.only.split(",") if s]
    bad = sorted(set(only) - set(SECTIONS))
    if bad:
        ap.error(f"--only: unknown section(s) {bad} (known: {', '.join(SECTIONS)})")
    OUT.mkdir(parents=True, exist_ok=True)
    results: dict = {"machine": machine(), "command": "bash bench/run.sh " + " ".join(argv or sys.argv[1:]),
                     "sections": {}, "errors": {}}
    t_all = time.perf_counter()
    import bench_filters
    import bench_ident
    import bench_nodes

    runners = {
        "filters": lambda: bench_filters.run(repeats=args.filter_repeats),
        "ident": bench_ident.run,
        "replay": bench_nodes.replay_speed,
        "nodes": lambda: bench_nodes.throughput(args.repeats),
        "memory": bench_nodes.memory,
    }
    for name in SECTIONS:
        if name not in only:
            continue
        print(f"[bench] {name} (load {load_average()})", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            results["sections"][name] = runners[name]()
            results["sections"][name]["seconds"] = time.perf_counter() - t0
            results["sections"][name]["load_average_after"] = load_average()
        except Exception as exc:  # one broken section must not lose the others' results
            results["errors"][name] = f"{type(exc).__name__}: {exc}"
            traceback.print_exc()
    results["player_failures"] = bench_nodes.PLAYER_FAILURES
    results["seconds"] = time.perf_counter() - t_all
    results["machine"]["load_average_end"] = load_average()
    (OUT / "results.json").write_text(json.dumps(results, indent=1, default=float))
    md = markdown(results)
    (OUT / "results.md").write_text(md)
    if not results["errors"] and set(only) == set(SECTIONS):
        target = REPO / "bench" / "RESULTS.md"
        target.write_text(with_notes(md, target.read_text() if target.exists() else ""))
    print(md)
    return 0


def with_notes(generated: str, previous: str) -> str:
    """``generated`` tables followed by ``previous``'s hand-written part (from the line :data:`NOTES`
    on; nothing when it has none)."""
    lines = previous.splitlines(keepends=True)
    start = next((i for i, line in enumerate(lines) if line.rstrip() == NOTES), None)
    if start is None:
        return generated
    return generated.rstrip("\n") + "\n\n" + "".join(lines[start:])


def markdown(res: dict) -> str:
    """The whole report: goals first, then one section per item."""
    import bench_filters
    import bench_ident
    import bench_nodes

    m = res["machine"]
    sec = res["sections"]
    out = [f"## Benchmarks\n\nProduced by `{res['command'].strip()}` on {m['time_utc']} "
           f"({m['cpus']} CPUs, load average {m['load_average']} at the start, {m['load_average_end']} at the end; "
           f"{res['seconds']:.0f} s). Every figure is a ratio or a comparison measured in the same run on the "
           f"same data; the machine is shared, so absolute times are only meaningful next to their peer's.\n"]
    goals = []
    for name, s in sec.items():
        for g, v in s.get("goals", {}).items():
            val = v["value"]
            goals.append([name, g.replace("_", " "), fmt(val) if isinstance(val, float) else val, v["target"],
                          "-" if v["met"] is None else "met" if v["met"] else "**missed**"])
    if goals:
        out.append("### Goals\n\n" + table(["item", "goal", "measured", "target", ""], goals) + "\n")
    if "filters" in sec:
        out.append(bench_filters.markdown(sec["filters"]))
    thr, rep, mem = sec.get("nodes"), sec.get("replay"), sec.get("memory")
    if thr or rep or mem:
        out.append(bench_nodes.markdown(thr, rep, mem))
    if res.get("player_failures"):
        f = res["player_failures"][0]
        out.append(f"bag_player --rate 0 failed {len(res['player_failures'])}x (first: {f['node']} on {f['bag']} "
                   f"after {f['after_s']:.1f} s: `{f['error']}`); those runs have no figures.\n")
    if "ident" in sec:
        out.append(bench_ident.markdown(sec["ident"]))
    if res["errors"]:
        out.append("### Errors\n\n" + "\n".join(f"- {k}: `{v}`" for k, v in res["errors"].items()) + "\n")
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
