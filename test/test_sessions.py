"""Who may speak, without ROS: policy_node's rule set replica binds a rule-model session only on
the rule model's own answer, takes newer versions of it only, and bounds what waits."""

from __future__ import annotations

import json

import pytest

from worldcloner_ros.envs import feature_schema_of
from worldcloner_ros.envs.streams import random_transitions
from worldcloner_ros.wire.codec import RejectKind, WireError
from worldcloner_ros.wire.messages import Expectation, RuleSnapshot
from worldcloner_ros.wire.rule_replica import RuleReplica
from worldcloner_ros.wire.sessions import MAX_UNVERIFIED
from worldcloner_ros.world_model import RuleModel

ENV_ID = "NovGrid-LavaHurts-8x8-v0"
SEED = 9
def _snapshot_text(session: str, model: RuleModel) -> str:
    return RuleSnapshot(session, model).to_wire()


def _learned(version_bumps: int = 0) -> RuleModel:
    stream = random_transitions(ENV_ID, 300, SEED)
    model = RuleModel(feature_schema_of(ENV_ID))
    model.update_batch(stream.prior_states, stream.actions, stream.next_states, stream.terminated, stream.goal_reached)
    model.version += version_bumps
    return model


def test_the_replica_binds_a_session_only_on_the_rule_models_word_and_takes_newer_versions() -> None:
    replica = RuleReplica(Expectation(ENV_ID, schema=feature_schema_of(ENV_ID)), "the dump_rules service")
    model = _learned()
    first = replica.offer(_snapshot_text("real", model))
    assert first.adopted is None and first.ask, "a session is not taken on a topic message's word"
    assert replica.offer(_snapshot_text("forged", model)).ask is False, "one question at a time"
    answer = replica.answer(_snapshot_text("real", model))  # the rule model answers for its own session
    assert answer.adopted is not None and replica.binding.session == "real"
    assert [e.kind for e in answer.rejected] == [] and answer.ask, "the forged session waits for the next answer"
    again = replica.answer(_snapshot_text("real", model))
    assert [e.kind for e in again.rejected] == [RejectKind.SESSION] and "forged" in str(again.rejected[0])
    with pytest.raises(WireError, match="version .* is not newer") as info:
        replica.offer(_snapshot_text("real", model))  # a replay of what is held
    assert info.value.kind is RejectKind.STALE
    newer = _learned(version_bumps=5)
    assert replica.offer(_snapshot_text("real", newer)).adopted.version == newer.version
    restarted = replica.offer(_snapshot_text("restarted", model))  # a new rule model process: its version may be lower
    assert restarted.ask and replica.answer(_snapshot_text("restarted", model)).adopted is not None
    assert replica.binding.session == "restarted" and replica.current.version == model.version


def test_unanswered_questions_are_asked_again_and_unverified_sessions_are_bounded() -> None:
    replica = RuleReplica(Expectation(ENV_ID, schema=feature_schema_of(ENV_ID)), "the dump_rules service")
    text = _snapshot_text("s0", _learned())
    assert replica.offer(text).ask
    assert replica.unanswered(), "no answer: the same sessions are asked about again"
    for k in range(1, MAX_UNVERIFIED + 1):
        replica.offer(json.dumps({**json.loads(text), "session": f"s{k}"}))
    with pytest.raises(WireError, match="sessions already wait") as info:
        replica.offer(json.dumps({**json.loads(text), "session": "one_too_many"}))
    assert info.value.kind is RejectKind.SESSION
