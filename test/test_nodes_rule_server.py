"""RuleModelServer without ROS: what rule_model_node does with the stream (duplicates, gaps,
sessions, freezing, detection -> relearning) and its atomic persistence across a restart."""

from __future__ import annotations

import json

import numpy as np
import pytest

from worldcloner_ros.envs import NUM_ACTIONS, NovGridBatch
from worldcloner_ros.wire.codec import RejectKind, WireError
from worldcloner_ros.wire.env_server import LockstepEnvServer
from worldcloner_ros.wire.messages import ActionBatch, NoveltyEventMessage, RuleModelStatus, RuleSnapshot
from worldcloner_ros.wire.rule_server import MODE_SUFFIX, RuleModelServer

ENV_ID = "NovGrid-LavaHurts-8x8-v0"
NUM_ENVS = 8
SEED = 4
LEARN_BATCHES = 800


def _stream(seed: int = SEED):
    """A LockstepEnvServer over a real env and a function giving its next transition text."""
    env_server = LockstepEnvServer(NovGridBatch(ENV_ID, NUM_ENVS, seed=seed), ENV_ID)
    env_server.reset()
    rng = np.random.default_rng(seed)

    def next_text() -> str:
        actions = rng.integers(0, NUM_ACTIONS, NUM_ENVS)
        return env_server.handle_actions(ActionBatch(env_server.seq + 1, ENV_ID, actions).to_wire()).text

    return env_server, next_text


def _server(tmp_path, **overrides) -> RuleModelServer:
    env = NovGridBatch(ENV_ID, 1)
    options = dict(state_file=tmp_path / "rules.json", rules_file=None, learning=True, detector_n=2, freeze_after=0, relearn_on_novelty=True)
    options.update(overrides)
    return RuleModelServer(env.schema, ENV_ID, **options)


def test_duplicates_are_skipped_gaps_counted_and_a_new_session_starts_fresh(tmp_path) -> None:
    server = _server(tmp_path)
    _, next_text = _stream()
    first, second, third = next_text(), next_text(), next_text()
    server.handle_transitions(first)
    server.handle_transitions(first)  # a republished reply: nothing learned twice
    server.handle_transitions(third)  # batch 2 never arrived
    assert server.transitions_seen == 2 * NUM_ENVS
    assert server.counts["transition_batches_duplicate"] == 1 and server.counts["transition_batches_missed"] == 1
    server.handle_transitions(second)  # late: older than what was seen
    assert server.counts["transition_batches_duplicate"] == 2
    _, other_session = _stream(seed=SEED + 1)
    server.handle_transitions(other_session())
    assert server.counts["env_sessions"] == 2 and server.transitions_seen == 3 * NUM_ENVS


def test_wrong_env_id_is_rejected(tmp_path) -> None:
    server = _server(tmp_path)
    _, next_text = _stream()
    payload = json.loads(next_text())
    payload["env_id"] = "NovGrid-LavaProof-8x8-v0"
    with pytest.raises(WireError) as info:
        server.handle_transitions(json.dumps(payload))
    assert info.value.kind is RejectKind.ENV_ID and server.transitions_seen == 0


def test_freeze_detect_relearn_and_restore_after_restart(tmp_path) -> None:
    server = _server(tmp_path, freeze_after=LEARN_BATCHES * NUM_ENVS)
    env_server, next_text = _stream()
    for _ in range(LEARN_BATCHES):
        assert server.handle_transitions(next_text()) == []
    assert not server.model.learning, "freeze_after_transitions froze it"
    frozen_version = server.version
    env_server.env.inject_novelty()
    events: list[str] = []
    while not events:
        events = server.handle_transitions(next_text())
    event = NoveltyEventMessage.from_wire(events[0])
    assert event.event_index == 0 and "schema" not in json.loads(events[0])["event"]
    assert server.model.learning, "relearn_on_novelty: the adapt phase learns again"
    assert event.rules_version == frozen_version, "detected against the frozen rules"
    assert server.version > frozen_version and server.counts["update_collision_resolution"] >= 1, "the violation itself is learned"
    for _ in range(20):
        server.handle_transitions(next_text())
    assert server.save_if_changed()
    restarted = _server(tmp_path, learning=False)  # the saved mode wins over the parameter
    assert restarted.loaded_from == tmp_path / "rules.json"
    assert restarted.model.to_json() == server.model.to_json() and restarted.model.learning
    assert json.loads((tmp_path / ("rules.json" + MODE_SUFFIX)).read_text()) == {"learning": True}
    assert not restarted.save_if_changed(), "nothing changed since the reload"


@pytest.mark.parametrize("generalise", [False, True])
def test_generalise_novelty_reaches_the_model(tmp_path, generalise: bool) -> None:
    server = _server(tmp_path, generalise_novelty=generalise)
    assert server.model.generalise_novelty is generalise


def test_a_shipped_rules_file_deploys_frozen(tmp_path) -> None:
    learner = _server(tmp_path / "a")
    _, next_text = _stream()
    for _ in range(50):
        learner.handle_transitions(next_text())
    learner.model.save(tmp_path / "shipped.json")
    deployed = _server(tmp_path / "b", rules_file=tmp_path / "shipped.json")
    assert not deployed.model.learning and len(deployed.model) == len(learner.model)
    status = RuleModelStatus.from_wire(deployed.status())
    assert status == RuleModelStatus(deployed.session, False, deployed.version, len(learner.model), 0, 0)
    snapshot = RuleSnapshot.from_wire(deployed.rule_set())
    assert snapshot.session == deployed.session and snapshot.model.to_json()["rules"] == learner.model.to_json()["rules"]
