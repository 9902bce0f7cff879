"""Soak run shared by ``bench/soak.py`` (one hour of data) and ``test/test_soak_short.py`` (not a test module).

One estimator node and one feeder node in this process on their own rclpy Context: the
feeder publishes torque (WrenchStamped) and joint-state (JointState velocity[0]) messages at
``rate_hz`` of *data* time, as fast as the node takes them (reliable keep-all on both sides;
at most ``window`` messages outstanding, so nothing is dropped by a queue), simulated from the
continuous seed-000 grey-box model (5 states, torque -> motor speed) sampled at 1 / rate_hz with
its own noise and a white torque (known truth); ``model`` selects another continuous model file.
Measured: resident memory (``/proc/self/statm``) after each chunk, the message accounting of the node, every /diagnostics status it published, the predictions it
published, and the wall time; with ``trace_heap``, also the Python heap (numpy arrays
included: numpy reports its buffers to tracemalloc) allocated after warm-up and still alive at
the end, the leak check that the middleware's own pools (native, outside tracemalloc, grown in
steps when the transport stalls) do not blur.
"""
from __future__ import annotations

import gc
import os
import time
import tracemalloc
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SOAK_MODEL = REPO / "config/models/seed000_greybox_continuous.yaml"
TORQUE = "/robot_arm/motor_torque"
JOINTS = "/robot_arm/joint_states"
PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mb() -> float:
    """Resident set size of this process in MiB."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * PAGE / 2**20


@dataclass
class SoakResult:
    """Figures of one soak run (memory in MiB, times in s)."""

    node: str
    data_seconds: float
    rate_hz: float
    sent: int = 0
    received: int = 0
    processed: int = 0
    late: int = 0
    rejected: int = 0
    buffered: int = 0
    steps: int = 0
    predictions_received: int = 0
    diagnostics_received: int = 0
    diagnostics_not_ok: int = 0
    diagnostics_not_ok_other: int = 0      # not OK for another reason than the NIS mean outside its chi-square band
    diagnostics_messages: list[str] = field(default_factory=list)
    resets: int = 0
    nis_mean: float = float("nan")
    nis_band: tuple[float, float] = (float("nan"), float("nan"))
    rss_after_warmup_mb: float = float("nan")
    rss_end_mb: float = float("nan")
    rss_max_mb: float = float("nan")
    rss_growth_mb: float = float("nan")
    heap_growth_mb: float = float("nan")   # Python heap allocated after warm-up, alive at the end (trace_heap)
    wall_s: float = 0.0
    messages_per_s: float = 0.0
    rss_trace: list[tuple[int, float]] = field(default_factory=list)

    @property
    def lost(self) -> int:
        """Messages sent but neither processed, late, rejected nor buffered by the node."""
        return self.sent - (self.processed + self.late + self.rejected + self.buffered)

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["lost"] = self.lost
        return out


def _spin_until(executor: Any, cond: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        executor.spin_once(timeout_sec=0.01)
    return cond()


def soak(node: str = "kalman", data_seconds: float = 3600.0, rate_hz: float = 1000.0, chunk: int = 2000,
         window: int = 400, warmup: float = 0.1, particles: int = 200, seed: int = 0,
         model: Path = SOAK_MODEL, progress: Any = None, trace_heap: bool = False) -> SoakResult:
    """Replay ``data_seconds`` of data at ``rate_hz`` through ``node`` ('kalman' or 'pf'); see module
    docstring (``trace_heap``: tracemalloc from warm-up to the end, which slows the run)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from estimator_cases import simulate
    from geometry_msgs.msg import WrenchStamped
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from kf_estimator.estimators.common import discrete_system
    from kf_estimator.model.model_file import load_model
    from kf_estimator.nodes.kalman_node import KalmanNode
    from kf_estimator.nodes.pf_node import PFNode

    period = 1.0 / rate_hz
    sys_d = discrete_system(load_model(model), period)
    params = {"model_file": str(model), "prediction_period": period, "qos": "reliable", "qos_depth": 0,
              "flush_timeout": 0.2, "diagnostics_period": 1.0, "sensor_timeout": 0.5}
    cls = KalmanNode if node == "kalman" else PFNode
    if node == "pf":
        params.update(particles=particles, seed=seed)
    total = int(round(data_seconds * rate_hz))
    res = SoakResult(node=f"{node}_node", data_seconds=data_seconds, rate_hz=rate_hz)

    ctx = Context()
    rclpy.init(context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    est = cls(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    feeder = rclpy.create_node("soak_feeder", context=ctx)
    executor.add_node(est)
    executor.add_node(feeder)
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    pub_u = feeder.create_publisher(WrenchStamped, TORQUE, qos)
    pub_y = feeder.create_publisher(JointState, JOINTS, qos)
    counts = {"pred": 0}
    base = f"/{est.get_name()}"

    def on_pred(_msg: Any) -> None:
        counts["pred"] += 1

    def on_diag(msg: Any) -> None:
        for st in msg.status:
            if st.name.startswith(base):
                res.diagnostics_received += 1
                if st.level != DiagnosticStatus.OK:
                    res.diagnostics_not_ok += 1
                    if any(not part.startswith("NIS mean") for part in st.message.split("; ")):
                        res.diagnostics_not_ok_other += 1
                    if len(res.diagnostics_messages) < 10:
                        res.diagnostics_messages.append(st.message)

    feeder.create_subscription(JointState, f"{base}/predicted/joint_states_velocity_0", on_pred, qos)
    feeder.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
    try:
        if not _spin_until(executor, lambda: pub_u.get_subscription_count() > 0
                           and pub_y.get_subscription_count() > 0, 20.0):
            raise RuntimeError("the node did not subscribe within 20 s")
        t0_ns, step_ns = 1_000 * 1_000_000_000, int(round(period * 1e9))
        mu, my = WrenchStamped(), JointState()
        my.name = ["motor"]
        x = np.zeros(sys_d.n)
        warm_at = int(warmup * total)
        t_start = time.monotonic()
        k = 0
        while k < total:
            n = min(chunk, total - k)
            u, y, X = simulate(sys_d.A, sys_d.B, sys_d.C, sys_d.D, sys_d.G, sys_d.Q, sys_d.R, sys_d.N, n + 1,
                               seed=seed + k, x0=x, u_std=0.05)
            x = X[n]
            for i in range(n):
                stamp = t0_ns + (k + i) * step_ns
                sec, nsec = divmod(stamp, 1_000_000_000)
                mu.header.stamp.sec, mu.header.stamp.nanosec = sec, nsec
                mu.wrench.torque.z = float(u[i, 0])
                pub_u.publish(mu)
                my.header.stamp.sec, my.header.stamp.nanosec = sec, nsec
                my.velocity = [float(y[i, 0])]
                pub_y.publish(my)
                res.sent += 2
                if res.sent - est.counters.received > window:
                    _spin_until(executor, lambda: res.sent - est.counters.received <= window // 2, 30.0)
            k += n
            _spin_until(executor, lambda: est.counters.received >= res.sent - window // 2, 30.0)
            if k >= warm_at and np.isnan(res.rss_after_warmup_mb):
                res.rss_after_warmup_mb = rss_mb()
                if trace_heap:
                    gc.collect()
                    tracemalloc.start()
            res.rss_trace.append((k, rss_mb()))
            if progress is not None:
                progress(k, total, res)
        _spin_until(executor, lambda: est.counters.received >= res.sent, 60.0)
        est.flush()
        _spin_until(executor, lambda: counts["pred"] >= est.counters.steps, 30.0)
        est.publish_diagnostics()
        _spin_until(executor, lambda: False, 0.3)
        res.wall_s = time.monotonic() - t_start
        c = est.counters
        res.received, res.processed, res.late = c.received, c.processed, c.late
        res.rejected, res.buffered, res.steps = c.rejected_total, len(est.buffer), c.steps
        res.predictions_received = counts["pred"]
        v = est.diagnostic_values()
        res.resets = int(v["resets"])
        res.nis_mean = float(v["nis_mean"])
        res.nis_band = (float(v["nis_band_low"]), float(v["nis_band_high"]))
        if tracemalloc.is_tracing():
            gc.collect()
            res.heap_growth_mb = tracemalloc.get_traced_memory()[0] / 2**20
        res.rss_end_mb = rss_mb()
        res.rss_max_mb = max(r for _, r in res.rss_trace)
        res.rss_growth_mb = res.rss_end_mb - res.rss_after_warmup_mb
        res.messages_per_s = res.sent / max(res.wall_s, 1e-9)
        return res
    finally:
        if tracemalloc.is_tracing():
            tracemalloc.stop()
        for nd in (est, feeder):
            executor.remove_node(nd)
            nd.destroy_node()
        executor.shutdown(timeout_sec=1.0)
        if ctx.ok():
            rclpy.shutdown(context=ctx)

