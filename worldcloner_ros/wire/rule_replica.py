"""policy_node's replica of the rule model's rule set, without ROS: which rule snapshots to
take, from whom.

The policy imagines with the rule set of the rule-model session it is bound to, and takes a
snapshot of that session only when its version is newer than the one it holds. A snapshot of
another session is not taken on its word: the replica asks the rule model itself (its
dump_rules service, whose reply is a snapshot) and binds whichever session that answer comes
from (:class:`~worldcloner_ros.wire.sessions.SessionBinding`). So a restarted rule model is
taken up after one question, and a rule set published under any other session is refuted and
counted. Everything else wrong with a snapshot (malformed, oversized, a rule set that does not
load) is a :class:`WireError` too, and the last good rule set stays.
"""

from __future__ import annotations

from dataclasses import dataclass

from worldcloner_ros.wire.codec import RejectKind, WireError, default_codec
from worldcloner_ros.wire.messages import Expectation, RuleSnapshot
from worldcloner_ros.wire.sessions import Offer, SessionBinding


@dataclass(frozen=True)
class Intake:
    """What one snapshot text led to."""

    adopted: RuleSnapshot | None  # the snapshot now imagined with, if it changed
    ask: bool  # a question to the rule model is due now
    rejected: tuple[WireError, ...] = ()  # snapshots the rule model's answer refuted, or its own if it does not load


class RuleReplica:
    """The bound session, the rule set adopted from it, and the questions to the rule model."""

    def __init__(self, expect: Expectation, authority: str) -> None:
        """``authority``: where answers come from (named in rejections, e.g. the service)."""
        self.expect = expect
        self.authority = authority
        self.binding = SessionBinding()
        self.current: RuleSnapshot | None = None

    def offer(self, text: str) -> Intake:
        """A snapshot from the rules topic; raises :class:`WireError` when it is rejected."""
        body = default_codec().decode(RuleSnapshot.NAME, text)
        session, version = body["session"], body["rules_version"]
        verdict = self.binding.offer(session, version)
        if verdict is Offer.STALE:
            raise WireError(RejectKind.STALE, f"{RuleSnapshot.NAME} version {version} of session {session} is not newer than "
                                              f"version {self.binding.version}, the one imagined with")
        if verdict is Offer.FOREIGN:
            raise WireError(RejectKind.SESSION, f"{RuleSnapshot.NAME} from session {session}: {self.binding.max_unverified} other "
                                                f"sessions already wait for {self.authority} to answer")
        if verdict is Offer.VERIFY:
            return Intake(None, self.binding.question())
        return Intake(self._adopt(body), False)

    def answer(self, text: str) -> Intake:
        """The rule model's own reply: binds its session, adopts its rule set if newer;
        raises :class:`WireError` only if the reply is no snapshot at all."""
        body = default_codec().decode(RuleSnapshot.NAME, text)
        rejected = [
            WireError(RejectKind.SESSION, f"{RuleSnapshot.NAME} from session {session}: {self.authority} answers for session {body['session']}")
            for session in self.binding.answer(body["session"])
        ]
        adopted = None
        if self.binding.offer(body["session"], body["rules_version"]) is Offer.ACCEPT:
            try:
                adopted = self._adopt(body)
            except WireError as error:
                rejected.append(error)
        return Intake(adopted, self.binding.question(), tuple(rejected))

    def unanswered(self) -> bool:
        """The question got no answer: ask again (True: a question is due now)."""
        self.binding.abandon()
        return self.binding.question()

    def _adopt(self, body: dict) -> RuleSnapshot:
        snapshot = RuleSnapshot.from_body(body, self.expect)
        self.binding.adopt(snapshot.version)
        self.current = snapshot
        return snapshot
