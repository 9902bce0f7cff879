"""Numerical health over 1,000,000 steps of each estimator on the seed-000 models (issue 8).

``python bench/numerical_health.py [--steps 1000000] [--models M ...] [--configs C ...] [--workers 3]
[--out bench/out/numerical_health.json]``

Every (estimator configuration, model) pair is one job of :func:`test/health_run.health_run`
(known-truth data of the sampled model, x/P/y finite every step, P symmetric and positive
semi-definite to round-off every 100 steps, NIS mean against its 99.9 % chi-square band, resets
by the divergence guard); jobs run in a process pool and each result is written as it
finishes, then printed as a table.
"""
from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))

from health_run import CONFIGS, MODELS, health_run  # noqa: E402


def job(config: str, model: str, steps: int) -> dict:
    """One run's figures (a dict, picklable)."""
    return health_run(config, model, steps).as_dict()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--models", nargs="+", default=["seed000_linsys1_continuous", "seed000_linsys2"],
                    choices=sorted(MODELS))
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--workers", type=int, default=3)
    ap.add_argument("--out", type=Path, default=REPO / "bench/out/numerical_health.json")
    args = ap.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    jobs = [(c, m) for m in args.models for c in args.configs if c != "armax" or MODELS[m] is None]
    results: list[dict] = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = {pool.submit(job, c, m, args.steps): (c, m) for c, m in jobs}
        for fut in as_completed(futures):
            c, m = futures[fut]
            try:
                results.append(fut.result())
            except Exception as exc:  # reported, not hidden
                results.append({"config": c, "model": m, "steps": args.steps, "error": f"{type(exc).__name__}: {exc}"})
            args.out.write_text(json.dumps(results, indent=1))
            r = results[-1]
            print(f"done {c} on {m}: {r.get('error') or 'ok'}", file=sys.stderr, flush=True)
    head = f"{'model':28} {'config':14} {'steps':>8} {'nonfinite':>9} {'max asym':>9} {'min eig/scale':>13} " \
           f"{'resets':>6} {'NIS mean':>9} {'NIS band 99.9%':>17} {'us/step':>8}"
    print(head)
    for r in sorted(results, key=lambda r: (r["model"], r["config"])):
        if "error" in r:
            print(f"{r['model']:28} {r['config']:14} error: {r['error']}")
            continue
        band = f"[{r['nis_band'][0]:.3f}, {r['nis_band'][1]:.3f}]"
        print(f"{r['model']:28} {r['config']:14} {r['steps']:>8} {r['nonfinite_steps']:>9} {r['max_asym_rel']:>9.1e} "
              f"{r['min_eig_rel']:>13.2e} {r['resets']:>6} {r['nis_mean']:>9.4g} {band:>17} {r['us_per_step']:>8.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
