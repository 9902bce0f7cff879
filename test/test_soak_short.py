"""Short soak (issue 8): 1 kHz data replayed as fast as possible through kalman_node and pf_node.

The shortened version of ``bench/soak.py`` (same code, :mod:`soak_run`): a few seconds of 1 kHz
known-truth data of the continuous seed-000 grey-box model. Nothing lost (every message sent is
received and processed, every step published), /diagnostics raises no problem but the NIS band
(no sensor timeout), the final NIS mean is in band, no reset, and memory after warm-up stays flat.

Memory: the Python heap (tracemalloc, numpy buffers included) allocated after warm-up and alive
at the end stays under 1 MiB (measured 0.26-0.34 MiB: rclpy's bounded per-publisher and take
buffers, the diagnostics windows; a node keeping every message it receives, tried by hand,
reaches 4.6 MiB on the kalman run); resident memory, which also holds the middleware's native
pools, only under a gross 16 MiB (they grow in steps when the transport stalls on a loaded
host: +5.6 MiB between two samples of a run slowed to 272 messages/s, against +0.3-0.7 MiB
otherwise).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

HERE = Path(__file__).resolve().parent


def soak(node: str, **kwargs: object) -> SimpleNamespace:
    """:func:`soak_run.soak` in a fresh interpreter, so the resident-memory figures are the
    node's alone and not those of whatever the pytest process ran before (measured: +5.4 MB
    between two samples in-process after 460 other tests, flat in a process of its own). Its own
    ROS domain too: a node of an earlier test whose participant has not yet left the graph would
    otherwise be a second /kalman_node there (the name-clash warning)."""
    code = ("import json, sys; sys.path.insert(0, %r); from soak_run import soak; "
            "print(json.dumps(soak(%r, **%r).as_dict()))" % (str(HERE), node, kwargs))
    env = dict(os.environ, ROS_DOMAIN_ID=str(110 + os.getpid() % 40))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return SimpleNamespace(**json.loads(out.stdout.strip().splitlines()[-1]))


@pytest.mark.parametrize("node,seconds", [("kalman", 4.0), ("pf", 2.0)])
def test_short_soak_loses_nothing_and_stays_green(node, seconds):
    r = soak(node, data_seconds=seconds, particles=100, warmup=0.3, chunk=500, trace_heap=True)
    sent = int(2 * seconds * 1000)
    assert r.sent == sent and r.received == sent and r.processed == sent
    assert r.late == 0 and r.rejected == 0 and r.buffered == 0 and r.lost == 0
    assert r.steps == seconds * 1000 and r.predictions_received == r.steps
    # green: nothing but the NIS-band check may warn (a consistent filter's NIS mean leaves its 99.9 % band
    # 5 % of the time: the 600 s soak measured 5.7 % of its statuses so), and the final NIS mean is in band
    assert r.diagnostics_received >= 2 and r.diagnostics_not_ok_other == 0, r.diagnostics_messages
    assert r.resets == 0
    assert r.nis_band[0] <= r.nis_mean <= r.nis_band[1]
    assert r.heap_growth_mb < 1.0, (r.heap_growth_mb, r.rss_trace)
    assert r.rss_growth_mb < 16.0, r.rss_trace
