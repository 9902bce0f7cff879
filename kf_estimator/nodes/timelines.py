"""Per-topic timelines of an estimator node: time jumps, their confirmation, stragglers and topic skew (no rclpy).

Every subscribed topic has its own timeline, the newest stamp it delivered since the node's
last reset (integer ns). A time jump is a property of ONE topic's timeline, never of the
relative position of two topics::

    reference   the topic's own newest stamp; for a topic that has not delivered since the
                reset, the newest stamp over all topics (none yet: every stamp is accepted)
    far         a stamp more than ``jump`` before or after its reference, and more than ``jump``
                from the newest stamp over all topics (a topic that paused while the others
                went on and resumes in line with them has no jump)
    near zero   a stamp below NEAR_ZERO_NS (the clock's first millisecond) that is far:
                an unset or defaulted clock, rejected at once (``bad_stamp``)
    held        a far stamp waits for confirmation (at most one per topic): the next message
                of the same topic confirms it when its stamp is later and within ``jump``
                of it; any other next message rejects the held one (``bad_stamp``: a lone
                jump) and is judged on its own
    confirmed   backward, for a topic that had a timeline: a time jump (the node resets once
                and starts a new timeline with the two messages). Forward, or for a topic
                without a timeline: the topic goes on there, no reset (a pause of its own, a
                topic joining skewed, see below); when the whole timeline moved forward, the
                reorder buffer finds a gap of more than ``jump`` without any message and the
                node resets there, once, whatever order the topics' messages came in
    straggler   after a reset, a message of another topic that is far from the new timeline
                but within ``jump`` of that topic's newest stamp before the reset: from the
                old timeline still in flight, LATE; a topic that delivers a stamp near the new
                timeline follows it; one that goes on beyond ``jump`` past its old newest stamp
                is judged like a new topic

So one far stamp, or any number of repeats of one far stamp, costs no reset; a topic that
really jumps back costs one reset, one message later.

Topic skew: the lead of the newest stamp of one topic over that of another (the topics the
caller names as silent left out). A lead up to ``jump`` is ordinary (the reorder buffer waits
for the lagging topic); a lead above ``jump`` that stays within ``jump / 2`` of one value
while BOTH topics deliver ``jump`` of their own stamp time and for SKEW_CONFIRM_S of
steady-clock time is a skew: a clock offset between publishers (a backlog delivered topic by
topic, as an executor may take it, moves one topic while the other stands still, or in chunks
whose leads change by seconds): counted once per
episode in :attr:`Timelines.skews` and named in :attr:`Timelines.skew` until the lead falls
back under ``jump``. Messages of a skewed topic are used as stamped.
"""
from __future__ import annotations

from enum import Enum
from typing import Any, Iterable, NamedTuple

#: stamps below this (ns) are near zero: the first millisecond of the clock
NEAR_ZERO_NS = 1_000_000
#: steady-clock seconds a lead above the jump threshold lasts before it counts as a topic skew
SKEW_CONFIRM_S = 2.0


class Kind(Enum):
    """What :meth:`Timelines.offer` decided for a message."""

    ACCEPT = "accept"        # push the message (and the items in ``Outcome.push``)
    LATE = "late"            # a straggler of the timeline before the last reset
    HELD = "held"            # waiting for the confirmation of a far stamp
    REJECT = "reject"        # a near-zero stamp (bad_stamp)
    JUMP = "jump"            # a confirmed jump: reset, then push ``Outcome.push``


class Held(NamedTuple):
    """A message with a far stamp waiting for the next message of its topic."""

    stamp: int
    item: Any
    own: bool        # the topic had a timeline when the message came (a jump, not a new topic)


class Outcome(NamedTuple):
    """The decision on one message.

    ``push``: (topic, stamp, item) to push into the reorder buffer in order (for ACCEPT: the
    held message this one confirmed, then this one; for JUMP: after the reset);
    ``dropped``: held messages rejected as lone jumps (``bad_stamp``), as (topic, Held);
    ``backward``: a JUMP goes back in time; ``reference``: the stamp the message was judged against.
    """

    kind: Kind
    push: tuple[tuple[str, int, Any], ...] = ()
    dropped: tuple[tuple[str, Held], ...] = ()
    backward: bool = False
    reference: int | None = None


_ACCEPT_ONE = Kind.ACCEPT


class Timelines:
    """The per-topic timelines of one node (module docstring); ``jump`` is ns."""

    def __init__(self, topics: Iterable[str], jump: int) -> None:
        self.topics = tuple(topics)
        self.jump = int(jump)
        self.newest_of: dict[str, int] = {}
        self.newest: int | None = None
        self.held: dict[str, Held] = {}
        self.stragglers: dict[str, int] = {}
        self.skews = 0                               # skew episodes seen (counted once each)
        self.skew: tuple[str, str, int] | None = None   # (leading, lagging topic, lead ns) of a standing skew
        # (lagging topic, its newest, leading topic, its newest, steady-clock s, lead) when the lead
        # passed jump or last left the band of jump / 2 around its value then
        self._episode: tuple[str, int, str, int, float, int] | None = None

    # -- the decision -------------------------------------------------------------------------
    def offer(self, topic: str, stamp: int, item: Any) -> Outcome | Kind:
        """Judge one message of ``topic`` (``item``: what to push); :data:`Kind.ACCEPT` alone for
        the common case (push this message), else an :class:`Outcome`."""
        jump = self.jump
        ref = self.newest_of.get(topic)
        if ref is not None and not self.held and ref - jump <= stamp <= ref + jump:
            if stamp > ref:
                self.newest_of[topic] = stamp
                if stamp > self.newest:   # type: ignore[operator]
                    self.newest = stamp
            return _ACCEPT_ONE
        dropped: tuple[tuple[str, Held], ...] = ()
        held = self.held.pop(topic, None)
        if held is not None:
            if held.stamp < stamp <= held.stamp + jump:
                return self._confirmed(topic, held, stamp, item)
            dropped = ((topic, held),)
        outcome = self._judge(topic, stamp, item)
        return outcome._replace(dropped=dropped) if dropped else outcome

    def _judge(self, topic: str, stamp: int, item: Any) -> Outcome:
        jump = self.jump
        ref = self.newest_of.get(topic)
        own = ref is not None
        if ref is None:
            ref = self.newest
            if ref is None:       # the first message of the timeline
                self._accepted(topic, stamp)
                return Outcome(Kind.ACCEPT, ((topic, stamp, item),))
            old = self.stragglers.get(topic)
            if old is not None:
                if abs(stamp - ref) <= jump:
                    del self.stragglers[topic]            # the topic follows the new timeline
                elif abs(stamp - old) <= jump:
                    return Outcome(Kind.LATE, reference=old)
                else:
                    del self.stragglers[topic]            # neither: a topic of its own from now on
        if abs(stamp - ref) <= jump or (own and abs(stamp - self.newest) <= jump):   # type: ignore[operator]
            self._accepted(topic, stamp)
            return Outcome(Kind.ACCEPT, ((topic, stamp, item),), reference=ref)
        if stamp < NEAR_ZERO_NS:
            return Outcome(Kind.REJECT, reference=ref)
        self.held[topic] = Held(stamp, item, own)
        return Outcome(Kind.HELD, reference=ref)

    def _confirmed(self, topic: str, held: Held, stamp: int, item: Any) -> Outcome:
        pair = ((topic, held.stamp, held.item), (topic, stamp, item))
        reference = self.newest_of.get(topic)
        if not held.own or reference is None or held.stamp > reference:
            # a topic joining far from the timeline (skewed) or going on ahead of its own last
            # stamp: no reset here (a gap of the whole timeline is the reorder buffer's to find)
            self._accepted(topic, stamp)
            return Outcome(Kind.ACCEPT, pair, reference=self.newest if reference is None else reference)
        backward = True
        old = dict(self.newest_of)
        old.pop(topic, None)
        self.restart()
        self.stragglers = old
        self._accepted(topic, stamp)
        push = list(pair)
        for other, h in list(self.held.items()):   # held messages near the new timeline follow it
            if abs(h.stamp - stamp) <= self.jump:
                del self.held[other]
                self.stragglers.pop(other, None)
                self._accepted(other, h.stamp)
                push.append((other, h.stamp, h.item))
        return Outcome(Kind.JUMP, tuple(push), backward=backward, reference=reference)

    def _accepted(self, topic: str, stamp: int) -> None:
        if stamp > self.newest_of.get(topic, stamp - 1):
            self.newest_of[topic] = stamp
        if self.newest is None or stamp > self.newest:
            self.newest = stamp

    # -- resets, the end of data --------------------------------------------------------------
    def restart(self) -> None:
        """A new timeline (a reset): no topic has delivered; held messages stay held."""
        self.newest_of = {}
        self.newest = None
        self.stragglers = {}
        self._episode = None
        self.skew = None

    def take_held(self) -> list[tuple[str, Held]]:
        """Every held message, removed (at the end of data: none can be confirmed any more)."""
        out = list(self.held.items())
        self.held.clear()
        return out

    def __len__(self) -> int:
        """Held messages."""
        return len(self.held)

    # -- skew ---------------------------------------------------------------------------------
    def check_skew(self, now: float, silent: Iterable[str] = ()) -> bool:
        """Update the skew state from the newest stamps of the topics not in ``silent`` at
        steady-clock time ``now`` (s); True when a skew episode starts being counted now (module
        docstring)."""
        newest_of = self.newest_of
        if len(newest_of) < 2:
            self._episode = self.skew = None
            return False
        if not silent and self._episode is None and self.newest - min(newest_of.values()) <= self.jump:
            return False          # the common case: no lead above jump, none standing
        quiet = set(silent) if silent else ()
        lead_t = lag_t = None
        for t, s in newest_of.items():
            if t in quiet:
                continue
            if lead_t is None or s > newest_of[lead_t]:
                lead_t = t
            if lag_t is None or s < newest_of[lag_t]:
                lag_t = t
        if lead_t is None or lag_t is None or newest_of[lead_t] - newest_of[lag_t] <= self.jump:
            self._episode = self.skew = None
            return False
        lead = newest_of[lead_t] - newest_of[lag_t]
        episode = self._episode
        if episode is None or episode[0] != lag_t or episode[2] != lead_t or (
                self.skew is None and abs(lead - episode[5]) > self.jump // 2):
            self._episode = (lag_t, newest_of[lag_t], lead_t, newest_of[lead_t], now, lead)
            if self.skew is not None:
                self.skew = (lead_t, lag_t, lead)
            return False
        if self.skew is not None:
            self.skew = (lead_t, lag_t, lead)
            return False
        if (newest_of[lag_t] - episode[1] >= self.jump and newest_of[lead_t] - episode[3] >= self.jump
                and now - episode[4] >= SKEW_CONFIRM_S):
            self.skew = (lead_t, lag_t, lead)
            self.skews += 1
            return True
        return False
