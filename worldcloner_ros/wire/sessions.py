"""Who is speaking on a stream, and whether what they say is new: sessions (one random id per
node process run) and their sequence numbers or versions. Nothing here knows about ROS or
about the payloads: any receiver of a sequenced or versioned stream can use it.

:class:`SequenceGuard` is rule_model_node's view of the transition stream, which several
env_node runs may feed (one session each): per session the next seq must fall within
``window`` of the last one seen. A farther jump is rejected and reported, never adopted,
unless ``confirm`` consecutive batches continue it (then the receiver, not the sender, fell
behind). The table of sessions is bounded (the least recently heard one is evicted) and a
session silent for ``expiry_s`` is forgotten, so forged session ids can neither grow it nor
pin a stale one.

:class:`SessionBinding` is policy_node's view of the rule sets: one source session at a time,
increasing versions, and another session bound only on the word of an authority the receiver
asks itself.
"""

from __future__ import annotations

import secrets
import time
from collections import Counter
from dataclasses import dataclass
from enum import Enum
from typing import Callable

#: How far past the last seen seq a batch may land and still be taken as the stream going on
#: (the topic keeps 100 messages per reader: a reader can lose at most that many at once).
SEQ_WINDOW = 1000
#: Consecutive batches that must continue a farther jump before it is adopted.
JUMP_CONFIRM = 3
#: Source sessions remembered at once (env_node runs feeding one rule model).
MAX_SESSIONS = 8
#: Seconds after which a silent session is forgotten.
SESSION_EXPIRY_S = 300.0


def new_session() -> str:
    """A random id for one process run (what ``session`` fields carry)."""
    return secrets.token_hex(8)


class Admit(str, Enum):
    NEW = "new"  # the stream going on: take it
    DUPLICATE = "duplicate"  # seen already (a republished reply) or older: skip it
    JUMP = "jump"  # too far ahead to be the stream going on: reject it


@dataclass(frozen=True)
class Admission:
    verdict: Admit
    last_seq: int  # the session's last accepted seq before this batch (0 for a new session)
    missed: int = 0  # batches skipped before this one (NEW only)


@dataclass
class _Source:
    last_seq: int
    heard_at: float
    run: tuple[int, int] | None = None  # (last seq, length) of a run of batches beyond the window


class SequenceGuard:
    """Per source session: new, duplicate, or a jump beyond the window (see the module doc)."""

    def __init__(self, source: str, counts: Counter[str], *, window: int = SEQ_WINDOW, confirm: int = JUMP_CONFIRM,
                 max_sessions: int = MAX_SESSIONS, expiry_s: float = SESSION_EXPIRY_S, clock: Callable[[], float] = time.monotonic) -> None:
        """``counts`` gets ``<source>_sessions_started`` / ``_expired`` / ``_evicted`` and
        ``sequence_jumps_adopted`` (e.g. the node's diagnostics counters)."""
        if window < 1 or confirm < 1 or max_sessions < 1 or expiry_s <= 0:
            raise ValueError(f"window, confirm and max_sessions must be >= 1 and expiry_s > 0; got {window}, {confirm}, {max_sessions}, {expiry_s}")
        self.window, self.confirm, self.max_sessions, self.expiry_s = window, confirm, max_sessions, expiry_s
        self._clock = clock
        self._sources: dict[str, _Source] = {}
        self._source = source
        self.counts = counts

    @property
    def sessions(self) -> int:
        """Source sessions remembered now (at most ``max_sessions``)."""
        return len(self._sources)

    def admit(self, session: str, seq: int) -> Admission:
        now = self._clock()
        self._expire(now)
        source = self._sources.get(session)
        if source is None:
            if len(self._sources) >= self.max_sessions:
                del self._sources[min(self._sources, key=lambda s: self._sources[s].heard_at)]
                self.counts[f"{self._source}_sessions_evicted"] += 1
            self._sources[session] = _Source(seq, now)
            self.counts[f"{self._source}_sessions_started"] += 1
            return Admission(Admit.NEW, 0)
        source.heard_at = now
        last = source.last_seq
        if seq <= last:
            return Admission(Admit.DUPLICATE, last)
        if seq - last > self.window:
            source.run = (seq, source.run[1] + 1) if source.run is not None and seq == source.run[0] + 1 else (seq, 1)
            if source.run[1] < self.confirm:
                return Admission(Admit.JUMP, last)
            self.counts["sequence_jumps_adopted"] += 1
        source.last_seq, source.run = seq, None
        return Admission(Admit.NEW, last, seq - last - 1)

    def _expire(self, now: float) -> None:
        for session in [s for s, source in self._sources.items() if now - source.heard_at > self.expiry_s]:
            del self._sources[session]
            self.counts[f"{self._source}_sessions_expired"] += 1


#: Sessions that may wait for the authority's word at once; more are rejected outright.
MAX_UNVERIFIED = 16


class Offer(str, Enum):
    ACCEPT = "accept"  # the bound session, a newer version: take it
    STALE = "stale"  # the bound session, not newer (a replay): reject it
    VERIFY = "verify"  # another session: ask the authority whether it now speaks
    FOREIGN = "foreign"  # too many sessions already wait for the authority: reject it


class SessionBinding:
    """Accept a stream from one source session at a time, in increasing versions.

    Another session is bound only on the word of an authority the receiver asks itself (for
    the rule set: rule_model_node's dump_rules service), never because a topic message claims
    it: a restarted source is taken up after one question, a forged session is refuted by the
    answer. Every session seen since a question was sent is judged by the next answer, so
    one arriving while a question is in flight is never judged by an older answer.
    """

    def __init__(self, max_unverified: int = MAX_UNVERIFIED) -> None:
        self.session: str | None = None
        self.version: int | None = None
        self.max_unverified = max_unverified
        self._waiting: set[str] = set()  # seen since the last question was sent
        self._asked: set[str] | None = None  # what the question in flight covers

    def offer(self, session: str, version: int) -> Offer:
        if session == self.session:
            return Offer.STALE if self.version is not None and version <= self.version else Offer.ACCEPT
        if session not in self._waiting and len(self._waiting) >= self.max_unverified:
            return Offer.FOREIGN
        self._waiting.add(session)
        return Offer.VERIFY

    def adopt(self, version: int) -> None:
        """A message of the bound session at ``version`` was taken."""
        self.version = version

    def question(self) -> bool:
        """True when a question to the authority is due now (sessions wait, none in flight)."""
        if self._asked is not None or not self._waiting:
            return False
        self._asked, self._waiting = self._waiting, set()
        return True

    def answer(self, session: str) -> list[str]:
        """The authority speaks for ``session``: bind it (a new one starts with no version);
        returns the asked sessions it refuted."""
        refuted = sorted((self._asked or set()) - {session})
        if session != self.session:
            self.session, self.version = session, None
        self._asked = None
        self._waiting.discard(session)
        return refuted

    def abandon(self) -> None:
        """The question got no answer: its sessions wait for the next one."""
        self._waiting |= self._asked or set()
        self._asked = None
