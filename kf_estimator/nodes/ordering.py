"""The data-mode hand-off of an estimator node: per-topic timelines -> reorder buffer -> steps.

:class:`DataOrdering` is a mixin of :class:`~kf_estimator.nodes.base.EstimatorNode`; it owns
the decisions on stamps (:mod:`kf_estimator.nodes.timelines`), the release of the reorder
buffer (:mod:`kf_estimator.nodes.scheduler`) and the flush when the inputs fall silent. It
uses the node's ``buffer``, ``timelines``, ``arrivals``, ``counters``, ``values``, ``_run``,
``_reset_state``, ``restart`` and ``get_logger``.
"""
from __future__ import annotations

import time
from typing import Any, Sequence

from .intake import Payload
from .scheduler import INPUT, MEASUREMENT, Verdict
from .timelines import Held, Kind, Outcome

_BUFFERED, _ACCEPT = Verdict.BUFFERED, Kind.ACCEPT   # module constants: _buffer runs per message

#: a flush after this many flush_timeouts of silence also releases the steps a topic has not
#: delivered yet (its last message may still be repaired by the transport)
FULL_FLUSH_FACTOR = 4.0


def _s(ns: int | None) -> str:
    return "none" if ns is None else f"{ns * 1e-9:.6f} s"


class DataOrdering:
    """Data mode: judge each stamp, buffer, release complete steps, flush on silence (module docstring)."""

    buffer: Any
    timelines: Any
    arrivals: Any
    counters: Any
    values: dict[str, Any]
    configured: bool

    def _buffer(self, stamp: int, payload: Payload) -> None:
        """One read message of ``payload.group.topic`` stamped ``stamp`` ns (under the node's lock)."""
        topic = payload.group.topic
        outcome = self.timelines.offer(topic, stamp, payload)
        if outcome is _ACCEPT:    # the common path
            if self.buffer.push(stamp, INPUT if payload.inputs else MEASUREMENT, payload, topic) is not _BUFFERED:
                self._late(topic, stamp)
                return
        else:
            self._decided(topic, stamp, outcome)
        silent = self.arrivals.quiet
        self._release(silent=silent)
        if self.timelines.check_skew(self.arrivals.last, silent):
            self.counters.topic_skew += 1
            lead, lag, ahead = self.timelines.skew
            self.get_logger().warning(
                f"topic skew: {lead} runs {ahead * 1e-9:.3f} s of stamp time ahead of {lag} (more than "
                f"time_jump_threshold {self.values['time_jump_threshold']:g} s); their messages are used as "
                "stamped, check the clocks of their publishers (counted in topic_skew)")

    def _decided(self, topic: str, stamp: int, outcome: Outcome) -> None:
        """Everything but the common case: lone jumps dropped, held, late, rejected, a time jump."""
        counters = self.counters
        for other, held in outcome.dropped:
            self._lone(other, held, stamp if other == topic else None)
        kind = outcome.kind
        if kind is Kind.HELD:
            return
        if kind is Kind.LATE:
            counters.late += 1
            self._warn(f"{topic}: late message (stamp {_s(stamp)}) from before the last time jump "
                       f"(that topic's newest stamp then: {_s(outcome.reference)})")
            return
        if kind is Kind.REJECT:
            counters.reject("bad_stamp")
            self._warn(f"{topic}: message rejected: stamp {_s(stamp)} is near zero (an unset clock) while the "
                       f"timeline is at {_s(outcome.reference)}")
            return
        if kind is Kind.JUMP:
            self.get_logger().warning(
                f"time jump {'backward' if outcome.backward else 'forward'}: {topic} stamp {_s(outcome.push[0][1])} "
                f"after {_s(outcome.reference)}, confirmed by its next message; resetting the estimator")
            counters.time_jumps += 1
            self.restart(timelines=False)
            self.arrivals.new_timeline(self.arrivals.last)
        for t, s, payload in outcome.push:
            if self.buffer.push(s, INPUT if payload.inputs else MEASUREMENT, payload, t) is not _BUFFERED:
                self._late(t, s)

    def _lone(self, topic: str, held: Held, next_stamp: int | None) -> None:
        """A held message its topic did not confirm: rejected (``bad_stamp``)."""
        self.counters.reject("bad_stamp")
        self._warn(f"{topic}: message rejected: stamp {_s(held.stamp)} is a lone jump of more than "
                   f"time_jump_threshold, not confirmed by the next message of the topic"
                   + (f" (stamp {_s(next_stamp)})" if next_stamp is not None else ""))

    def _late(self, topic: str, stamp: int) -> None:
        self.counters.late += 1
        done = self.buffer.last_time
        self._warn(f"{topic}: late message (stamp {_s(stamp)}, already processed up to {_s(done)}); "
                   "increase reorder_window")

    def _release(self, flush: bool = False, silent: Sequence[str] = (), delivered: bool = False) -> None:
        """Run the released steps (:meth:`ReorderBuffer.release`'s arguments); a gap of more than
        time_jump_threshold without any message (:attr:`ReorderBuffer.gap`) is a forward time
        jump: reset, new grid, release on."""
        buffer = self.buffer
        while True:
            steps = buffer.release(flush=flush, silent=silent, delivered=delivered)
            if steps:
                self._run(steps)
            if buffer.gap is None:
                return
            self.get_logger().warning(
                f"time jump forward: no message from {_s(buffer.last_time)} to {_s(buffer.gap)} (more than "
                f"time_jump_threshold {self.values['time_jump_threshold']:g} s); resetting the estimator")
            self.counters.time_jumps += 1
            self._reset_state()
            buffer.regrid()

    def _on_idle_check(self) -> None:
        """After ``flush_timeout`` s without a message, process the steps every topic that was
        delivering has delivered (after FULL_FLUSH_FACTOR times as long: everything); silent
        topics stop holding steps back. A check that runs late (the executor itself was
        stalled) only re-arms: queued messages go first."""
        now = time.monotonic()
        stalled = now - self._last_idle_check > 2 * self._idle_interval
        self._last_idle_check = now
        with self._lock:
            if stalled:
                return
            arrivals = self.arrivals
            arrivals.quiet = arrivals.silent(now)
            if not len(self.buffer):
                return
            idle = now - arrivals.last
            timeout = self.values["flush_timeout"]
            if idle >= FULL_FLUSH_FACTOR * timeout:
                self._release(flush=True)
            elif idle >= timeout:
                # the topics that were still delivering when the data stopped: one of them may
                # still deliver its last message (a sample the transport repairs)
                self._release(delivered=True, silent=arrivals.silent(arrivals.last))
            elif arrivals.quiet:
                self._release(silent=arrivals.quiet)

    def flush(self) -> None:
        """Process everything in the reorder buffer now; held messages can no longer be
        confirmed and are rejected (data mode; at the end of data; nothing when not configured)."""
        if not self.configured:
            return
        with self._lock:
            for topic, held in self.timelines.take_held():
                self._lone(topic, held, None)
            self._release(flush=True)
