"""Time ordering for the estimator nodes: reorder buffer and prediction grid (no rclpy).

Data mode (what the node does with header stamps; all times are integer nanoseconds)::

    grid        t_k = t0 + k * period            t0 = earliest stamp in the buffer at the first release
    step of s   k(s) = floor((s - t0 + period // 2) / period)     nearest grid point, ties -> later step
    watermark   per topic: newest stamp that topic delivered - reorder_window; the buffer's
                watermark is the smallest over the subscribed topics (``topics``), leaving out
                the topics the caller names as silent (no message for flush_timeout). A topic
                that has not delivered yet in this timeline holds everything back. Without
                ``topics`` all messages count as one topic (newest stamp - reorder_window).
    release     every step k with t_k + period - period // 2 <= watermark (no message that is
                not late can still fall on it), in order; steps without messages are released
                too (predict-only); ``flush`` releases everything buffered
    gap         no buffered message for more than ``jump`` past the last released step: the
                release stops there and :attr:`ReorderBuffer.gap` is set, so that the caller
                resets and calls :meth:`ReorderBuffer.regrid` instead of releasing the empty
                steps of the gap one by one
    late        a message whose step is <= the last released step (counted, never used)

Time jumps (a topic's stamps going back or forward by more than ``jump``) are judged per topic
before a message reaches the buffer: :mod:`kf_estimator.nodes.timelines`.

Because each topic is delivered in order (one DDS writer per topic), the watermark rule makes
the released steps independent of the relative delay between topics: the same stamps give the
same steps at any replay rate. ``reorder_window`` is the tolerance for stamps out of order
WITHIN a topic (and the extra stamp time every step waits for).

Within a step, items come in (stamp, rank, arrival) order; rank 0 = input, 1 = measurement,
so inputs go before measurements with equal stamps.
"""
from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass
from enum import Enum
from typing import Any, Iterable, NamedTuple, Sequence

INPUT = 0
MEASUREMENT = 1
ALL = ""   # the one pseudo-topic of a buffer without ``topics``


def seconds_to_ns(seconds: float) -> int:
    """Seconds (float) -> integer nanoseconds (rounded)."""
    return int(round(float(seconds) * 1e9))


class Verdict(Enum):
    """What :meth:`ReorderBuffer.push` did with a message."""

    BUFFERED = "buffered"
    LATE = "late"


# the members as module constants: push() runs once per message, and an attribute lookup on the Enum
# class costs more than a global
_BUFFERED, _LATE = Verdict.BUFFERED, Verdict.LATE
_heappush = heapq.heappush


class Item(NamedTuple):
    """One buffered message: ``stamp`` ns, ``rank`` (INPUT / MEASUREMENT), ``seq`` (arrival
    number), ``payload`` (opaque). The buffer's heap entry itself: as a tuple it orders by
    (stamp, rank, seq), which is unique, so payloads are never compared."""

    stamp: int
    rank: int
    seq: int
    payload: Any


_new_item = tuple.__new__   # Item(...) without NamedTuple's Python-level __new__ (once per message)


@dataclass(slots=True)
class Step:
    """One released grid step: index ``k``, grid time ``t`` ns, its items in processing order."""

    k: int
    t: int
    items: list[Item]


class Grid:
    """The prediction grid ``t_k = t0 + k * period`` (ns) and the nearest-step rule."""

    def __init__(self, t0: int, period: int) -> None:
        if period <= 0:
            raise ValueError(f"prediction period must be > 0 ns, found {period}")
        self.t0 = int(t0)
        self.period = int(period)

    def step_of(self, stamp: int) -> int:
        """Grid step a stamp (ns) falls on (nearest, ties to the later step)."""
        return (int(stamp) - self.t0 + self.period // 2) // self.period

    def time_of(self, k: int) -> int:
        """Grid time of step ``k`` (ns)."""
        return self.t0 + k * self.period

    def last_closed(self, watermark: int) -> int:
        """The last step on which no stamp >= ``watermark`` can fall."""
        return self.step_of(watermark) - 1


class ReorderBuffer:
    """Bounded reorder buffer releasing grid steps in stamp order (see module docstring).

    ``period``, ``window`` and ``jump`` (the largest gap of empty steps released) are ns;
    ``capacity`` bounds the number of buffered items (the oldest steps are released early when
    it is exceeded); ``topics``: the subscribed topics whose per-topic watermark gates the
    release (None: one watermark).
    """

    def __init__(self, period: int, window: int, jump: int, capacity: int = 100_000,
                 topics: Sequence[str] | None = None) -> None:
        if window < 0:
            raise ValueError(f"reorder window must be >= 0 ns, found {window}")
        if jump <= window:
            raise ValueError(f"time jump threshold ({jump} ns) must exceed the reorder window ({window} ns)")
        self.period = int(period)
        self.window = int(window)
        self.jump = int(jump)
        self.capacity = int(capacity)
        self.topics: tuple[str, ...] = tuple(topics) if topics is not None else (ALL,)
        self._seq = itertools.count()
        self.restart()

    def restart(self) -> None:
        """Forget everything (new timeline): no grid, nothing buffered, nothing released."""
        self._heap: list[Item] = []
        self.newest: int | None = None
        self.newest_of: dict[str, int] = {}
        self.regrid()

    def regrid(self) -> None:
        """Drop the grid and what was released, keep what is buffered (after a :attr:`gap`): the
        next release anchors a new grid at the earliest buffered stamp."""
        self.grid: Grid | None = None
        self.last_k: int | None = None
        self._open_from: int | None = None   # smallest stamp not on a released step (None: none released)
        self.gap: int | None = None          # the stamp after a gap the last release stopped at

    def __len__(self) -> int:
        return len(self._heap)

    @property
    def last_time(self) -> int | None:
        """Grid time of the last released step (ns), or None."""
        if self.grid is None or self.last_k is None:
            return None
        return self.grid.time_of(self.last_k)

    def push(self, stamp: int, rank: int, payload: Any, topic: str | None = None) -> Verdict:
        """Offer one message of ``topic`` (one of ``topics``; None without them); only BUFFERED ones are kept."""
        stamp = int(stamp)
        topic = ALL if topic is None else topic
        newest = self.newest
        open_from = self._open_from
        if open_from is not None and stamp < open_from:   # step_of(stamp) <= last_k
            return _LATE
        _heappush(self._heap, _new_item(Item, (stamp, rank, next(self._seq), payload)))
        if newest is None or stamp > newest:
            self.newest = stamp
        newest_of = self.newest_of
        if stamp > newest_of.get(topic, stamp - 1):
            newest_of[topic] = stamp
        return _BUFFERED

    def watermark(self, silent: Iterable[str] = ()) -> int | None:
        """Smallest per-topic newest stamp - window over the topics not in ``silent`` (None: a
        topic has not delivered yet); the global newest - window when every topic is silent."""
        if self.newest is None:
            return None
        newest_of = self.newest_of
        if silent:
            quiet = set(silent)
            waiting: Sequence[str] = [t for t in self.topics if t not in quiet]
        else:   # the common case: every topic counts (no set or list built per message)
            waiting = self.topics
        low = None
        for t in waiting:
            stamp = newest_of.get(t)
            if stamp is None:
                return None
            if low is None or stamp < low:
                low = stamp
        return (self.newest if low is None else low) - self.window

    def release(self, flush: bool = False, silent: Iterable[str] = (), delivered: bool = False) -> list[Step]:
        """Steps that are complete, oldest first; topics in ``silent`` do not hold steps back.

        ``flush``: every buffered step; ``delivered``: the steps up to the one of the smallest
        newest stamp over the topics not in ``silent`` that delivered in this timeline (at the end
        of data: what every topic still delivering has delivered, no window)."""
        heap = self._heap
        self.gap = None
        if not heap:
            return []
        grid = self.grid or Grid(heap[0][0], self.period)  # anchored at the first real release
        assert self.newest is not None
        t0, period = grid.t0, grid.period
        half = period // 2
        if flush:
            last = (self.newest - t0 + half) // period                 # grid.step_of(newest)
        elif delivered:
            quiet = set(silent)
            stamps = [s for t, s in self.newest_of.items() if t not in quiet]
            last = (min(stamps) - t0 + half) // period if stamps else -1
        else:
            mark = self.watermark(silent)
            last = -1 if mark is None else (mark - t0 + half) // period - 1   # grid.last_closed(mark)
        if len(heap) > self.capacity:
            last = max(last, grid.step_of(heapq.nsmallest(len(heap) - self.capacity, heap)[-1][0]))
        first = 0 if self.last_k is None else self.last_k + 1
        if last < first:
            return []
        self.grid = grid
        pop = heapq.heappop
        end = t0 + first * period - half   # stamps below end fall on steps < first
        gap = self.jump
        steps: list[Step] = []
        k = first - 1
        while k < last:
            if heap and heap[0][0] - end > gap:    # a gap of more than jump without a message
                self.gap = heap[0][0]
                break
            k += 1
            end += period                          # step_of(stamp) <= k  <=>  stamp < end
            items: list[Item] = []
            while heap and heap[0][0] < end:
                items.append(pop(heap))
            steps.append(Step(k, t0 + k * period, items))
        if k >= first:
            self.last_k = k
            self._open_from = end
        return steps


class InputHold:
    """Zero-order hold of ``m`` input channels: each keeps its last value (0 before any)."""

    def __init__(self, m: int) -> None:
        self.values = [0.0] * m
        self.seen = [False] * m

    def update(self, index: int, value: float) -> None:
        """Hold ``value`` on channel ``index`` from now on."""
        self.values[index] = float(value)
        self.seen[index] = True

    def reset(self) -> None:
        """Back to zeros, nothing seen."""
        self.values = [0.0] * len(self.values)
        self.seen = [False] * len(self.seen)


class SensorWatch:
    """Per-topic time of the last accepted measurement and the sensor-timeout rule (ns)."""

    def __init__(self, topics: list[str], timeout: int) -> None:
        self.timeout = int(timeout)
        self.last: dict[str, int | None] = {t: None for t in topics}
        self.start: int | None = None

    def seen(self, topic: str, t: int) -> None:
        """A measurement of ``topic`` at time ``t``."""
        self.last[topic] = t

    def timed_out(self, now: int) -> list[str]:
        """Topics without a measurement for more than ``timeout`` at time ``now``."""
        if self.start is None:
            self.start = now
        out = []
        for topic, t in self.last.items():
            ref = self.start if t is None else t
            if now - ref > self.timeout:
                out.append(topic)
        return out

    def reset(self) -> None:
        """Forget all times (new timeline)."""
        self.last = {t: None for t in self.last}
        self.start = None
