"""Node parameters: every one described, the shipped config/worldcloner.yaml names exactly
the declared ones with their defaults, and a node really loads a parameter file."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
import yaml
from std_srvs.srv import Trigger

from worldcloner_ros.nodes import env_node, policy_node, recorder_node, rule_model_node
from worldcloner_ros.wire import names
from worldcloner_ros.wire.messages import EnvReset, NoveltyInjection

CONFIG = Path(__file__).resolve().parents[1] / "config" / "worldcloner.yaml"
NODES = {f"{names.NAMESPACE}/{names.ENV_NODE}": env_node.PARAMS,
         f"{names.NAMESPACE}/{names.RULE_MODEL_NODE}": rule_model_node.PARAMS,
         f"{names.NAMESPACE}/{names.POLICY_NODE}": policy_node.PARAMS,
         f"{names.NAMESPACE}/{names.RECORDER_NODE}": recorder_node.PARAMS}


def test_every_parameter_has_a_description_and_a_unique_name() -> None:
    for node, params in NODES.items():
        assert len({p.name for p in params}) == len(params), node
        for param in params:
            assert len(param.description) > 20, f"{node} {param.name}: describe why it exists"


def test_shipped_config_names_every_declared_parameter_with_its_default() -> None:
    config = yaml.safe_load(CONFIG.read_text())
    assert set(config) == set(NODES)
    for node, params in NODES.items():
        values = config[node]["ros__parameters"]
        assert set(values) == {p.name for p in params}, node
        for param in params:
            assert values[param.name] == param.default and type(values[param.name]) is type(param.default), f"{node} {param.name}"


@pytest.mark.ros
def test_env_node_loads_a_parameter_file(node_factory, ros_client, tmp_path) -> None:
    config = yaml.safe_load(CONFIG.read_text())
    config[f"{names.NAMESPACE}/{names.ENV_NODE}"]["ros__parameters"].update(num_envs=3, env_id="NovGrid-Empty-8x8-v0", render_rate_hz=0.0)
    params_file = tmp_path / "params.yaml"
    params_file.write_text(yaml.safe_dump(config))
    env = node_factory("env_node", params_file=params_file)
    reply = ros_client.call(Trigger, names.RESET, Trigger.Request(), (env,))
    reset = EnvReset.from_wire(reply.message)
    assert reset.num_envs == 3
    assert env.stop(sig=signal.SIGTERM) == 0, env.log()  # SIGTERM is a clean shutdown too


@pytest.mark.ros
def test_env_node_namespace_and_names_are_remappable(node_factory, ros_client) -> None:
    env = node_factory("env_node", remaps={"__ns": "/robot1", names.INJECT_NOVELTY: "inject"}, num_envs=2, render_rate_hz=0.0)
    reply = ros_client.call(Trigger, "/robot1/env/reset", Trigger.Request(), (env,))
    assert EnvReset.from_wire(reply.message).num_envs == 2
    injected = ros_client.call(Trigger, "/robot1/inject", Trigger.Request(), (env,))
    assert NoveltyInjection.from_wire(injected.message).novelty_injected
    assert env.stop() == 0
