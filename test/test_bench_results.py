"""bench/RESULTS.md: a complete benchmark run replaces the generated tables and keeps the
hand-written notes below them (bench/run_all.py ``with_notes``)."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench"


def _run_all():
    sys.path.insert(0, str(BENCH))  # run_all imports its sibling ``common``
    try:
        spec = importlib.util.spec_from_file_location("bench_run_all", BENCH / "run_all.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(BENCH))


def test_a_complete_run_keeps_the_hand_written_notes() -> None:
    run_all = _run_all()
    previous = (f"## Benchmarks\n\nold table | 1 |\n\n{run_all.NOTES}\n\nwritten by hand, 97.33 %\n\n"
                "### Long runs\n\nkept too\n")
    out = run_all.with_notes("## Benchmarks\n\nnew table | 2 |\n\n\n", previous)
    assert out.startswith("## Benchmarks\n\nnew table | 2 |\n\n" + run_all.NOTES + "\n")
    assert "old table" not in out
    assert out.endswith(f"{run_all.NOTES}\n\nwritten by hand, 97.33 %\n\n### Long runs\n\nkept too\n")


def test_without_notes_the_tables_alone() -> None:
    run_all = _run_all()
    assert run_all.with_notes("tables\n", "") == "tables\n"
    # a heading that only contains the words is not the notes' heading
    assert run_all.with_notes("tables\n", "x\n### Notes on the measured figures, old\nnot kept\n") == "tables\n"


def test_results_file_has_the_notes_heading_once() -> None:
    run_all = _run_all()
    lines = (BENCH / "RESULTS.md").read_text().splitlines()
    assert lines.count(run_all.NOTES) == 1
