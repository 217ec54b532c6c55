"""policy_node: the WorldCloner agent (PPO + imagination) driving env_node over ROS.

The core's :class:`~worldcloner_ros.agent.lifecycle.WorldClonerAgent` runs in a worker thread
on a :class:`~worldcloner_ros.nodes.ros_batch_env.RosBatchEnv`, exactly as it runs in-process
on ``NovGridBatch``. Loaded from a checkpoint it deploys (policy frozen); the first event on
``/worldcloner/novelty`` switches it into adaptation with imagination mixing at ``eta``, using
the local rule-set replica kept from ``/worldcloner/rules``. Publishes
``/worldcloner/policy/actions`` (through the env proxy), ``/worldcloner/policy/status``
(policy_status, latched) and ``/diagnostics``; service ``/worldcloner/policy/save_checkpoint``.
Saves a checkpoint on request and on shutdown.
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
from rclpy._rclpy_pybind11 import RCLError  # rclpy exposes its C errors only here
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.task import Future
from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import Trigger

from worldcloner_ros.agent.lifecycle import WorldClonerAgent
from worldcloner_ros.envs import feature_schema_of
from worldcloner_ros.experiments.settings import SETTINGS, setting, shipped_checkpoint_of_env
from worldcloner_ros.nodes import qos
from worldcloner_ros.nodes.ros_batch_env import LoopStopped, RosBatchEnv
from worldcloner_ros.nodes.runtime import DIAGNOSTICS_PERIOD, Diagnostics, Param, declare_params, run_node
from worldcloner_ros.wire import names
from worldcloner_ros.wire.codec import WireError
from worldcloner_ros.wire.messages import CheckpointSaved, Expectation, NoveltyEventMessage, PolicyStatus
from worldcloner_ros.wire.rule_replica import Intake, RuleReplica

#: ``eta`` parameter value meaning "the setting's own mixing ratio".
SETTING_ETA = -1.0
#: Episodes averaged for the status's mean return.
RETURN_WINDOW = 50
#: Executor threads: one serves the wire while another may wait in a service callback.
EXECUTOR_THREADS = 3
#: Seconds a save_checkpoint call waits for the agent thread to reach its next step.
SAVE_WAIT_S = 30.0
#: How often a due question to the rule model is sent / its answer looked for (seconds).
QUESTION_POLL_S = 0.1
#: Seconds a question to the rule model may go unanswered before it is asked again.
QUESTION_TIMEOUT_S = 5.0

PARAMS = (
    Param("env_id", "NovGrid-LavaHurts-8x8-v0", "gymnasium id of the env env_node runs (transitions of others are rejected)"),
    Param("checkpoint", "", "checkpoint directory to deploy (empty: the shipped one for env_id, else a fresh policy that pretrains)"),
    Param("setting", "paper", f"adaptation setting, one of {sorted(SETTINGS)} (paper: eta 0.6, n 2, no-rule = no change)"),
    Param("checkpoint_out", "", "directory save_checkpoint and shutdown write to (empty: do not save)"),
    Param("eta", SETTING_ETA, "mixing ratio: fraction of real transitions in the adaptation update buffer (-1: the setting's; paper 0.6)"),
    Param("seed", 0, "seed of the policy's sampling and of the imagined env copies"),
    Param("real_steps", 0, "stop driving after this many real env steps, all copies (0: until shutdown)"),
    Param("step_timeout_s", 2.0, "seconds to wait for a transition batch before asking again with the same seq"),
    Param("max_resends", 5, "unanswered re-asks before resynchronising through the env reset service"),
    Param("ready_timeout_s", 60.0, "seconds to wait for env_node's reset service and topics at start"),
    Param("status_period_s", 1.0, "seconds between policy_status messages"),
    DIAGNOSTICS_PERIOD,
)


class PolicyNode(Node):
    """Thin ROS front of the core agent; the agent owns every learning decision."""

    def __init__(self) -> None:
        super().__init__(names.POLICY_NODE, namespace=names.NAMESPACE)
        p = declare_params(self, PARAMS)
        self.params = p
        self.expect = Expectation(p["env_id"], schema=feature_schema_of(p["env_id"]))
        self.env = RosBatchEnv(
            self, p["env_id"], step_timeout_s=p["step_timeout_s"], max_resends=p["max_resends"],
            ready_timeout_s=p["ready_timeout_s"], on_reject=lambda error, where: self.diagnostics.reject(error, where),
        )
        self.diagnostics = Diagnostics(self, p["diagnostics_period_s"], "policy", self.env.counts)
        wire = MutuallyExclusiveCallbackGroup()
        self.checkpoint = Path(p["checkpoint"]) if p["checkpoint"] else shipped_checkpoint_of_env(p["env_id"])
        self.agent: WorldClonerAgent | None = None
        self.replica = RuleReplica(self.expect, f"the rule model's {self.resolve_service_name(names.DUMP_RULES)} service")
        self._question: Future | None = None
        self._question_due = False
        self._asked_at = 0.0
        self.novelty_seen = False
        self.stopped = False
        self._status = self.create_publisher(String, names.POLICY_STATUS, qos.POLICY_STATUS)
        self._novelty_topic = self.resolve_topic_name(names.NOVELTY)
        self._rules_topic = self.resolve_topic_name(names.RULES)
        self.create_subscription(String, names.NOVELTY, self._on_novelty, qos.NOVELTY, callback_group=wire)
        self.create_subscription(String, names.RULES, self._on_rules, qos.RULES, callback_group=wire)
        self._dump_rules = self.create_client(Trigger, names.DUMP_RULES, callback_group=wire)
        self.create_timer(QUESTION_POLL_S, self._pump_question, callback_group=wire)
        self.create_service(Trigger, names.SAVE_CHECKPOINT, self._on_save, callback_group=MutuallyExclusiveCallbackGroup())
        self.create_timer(p["status_period_s"], self.publish_status)
        self._worker = threading.Thread(target=self._drive, name="agent", daemon=True)
        self._worker.start()

    # -- agent thread -------------------------------------------------------------------------

    def _drive(self) -> None:
        """Build the agent on the ROS env, then iterate rollouts until the budget or shutdown."""
        p = self.params
        try:
            self.get_logger().info(f"waiting for env_node ({self.env.reset_service}, up to {p['ready_timeout_s']:.0f} s)")
            self.env.reset()
            adaptation = replace(setting(p["setting"]), in_process_world_model=False)
            if p["eta"] != SETTING_ETA:
                adaptation = replace(adaptation, eta=p["eta"])
            if self.checkpoint is not None:
                self.agent = WorldClonerAgent.load(self.checkpoint, self.env, adaptation, seed=p["seed"])
                self.agent.deploy()
                self.get_logger().info(f"deployed checkpoint {self.checkpoint}")
            else:
                self.agent = WorldClonerAgent(self.env, adaptation=adaptation, seed=p["seed"])
                self.get_logger().info("no checkpoint: a fresh policy pretrains")
            if self.replica.current is not None:  # adopted before the agent existed
                self.agent.set_world_model(self.replica.current.model)
            self.publish_status()
            while p["real_steps"] == 0 or self.agent.real_steps < p["real_steps"]:
                self.agent.iterate()
                self.publish_status()
        except LoopStopped:
            pass
        except Exception as error:  # the node stays up to report it; the loop cannot go on
            if isinstance(error, RCLError) and not self.context.ok():
                return  # SIGINT/SIGTERM shut the context down while this thread was publishing
            self.get_logger().error(f"agent loop stopped: {type(error).__name__}: {error}")
            raise
        finally:
            self.stopped = True
            self.publish_status()

    # -- executor threads ---------------------------------------------------------------------

    def _on_novelty(self, msg: String) -> None:
        try:
            event = NoveltyEventMessage.from_wire(msg.data, self.expect)
        except WireError as error:
            self.diagnostics.reject(error, self._novelty_topic)
            return
        self.diagnostics.count("novelty_events_received")
        self.novelty_seen = True
        self.env.post(lambda: self._adapt(event))

    def _adapt(self, event: NoveltyEventMessage) -> None:
        assert self.agent is not None
        before = self.agent.phase
        self.agent.notify_novelty(event)
        if self.agent.phase is not before:
            self.get_logger().warning(f"novelty event {event.event_index}: {before.value} -> {self.agent.phase.value} (eta {self.agent.adaptation.eta})")
        self.publish_status()

    def _on_rules(self, msg: String) -> None:
        """A rule snapshot: taken if it is the bound session's next; another session is asked
        about (the rule model's dump_rules service answers for itself)."""
        self.diagnostics.count("rule_snapshots_received")
        try:
            intake = self.replica.offer(msg.data)
        except WireError as error:
            self.diagnostics.reject(error, self._rules_topic)
            return
        self._take(intake)

    def _pump_question(self) -> None:
        """Send a due question once the service is there; take its answer; re-ask one unanswered."""
        question = self._question
        if question is not None and question.done():
            self._question = None
            try:
                self._take(self.replica.answer(question.result().message))
            except WireError as error:
                self.diagnostics.reject(error, self._dump_rules.srv_name)
        elif question is not None and time.monotonic() - self._asked_at > QUESTION_TIMEOUT_S:
            self._question = None
            self.diagnostics.count("rule_model_questions_unanswered")
            self._question_due = self.replica.unanswered()
        if self._question is None and self._question_due and self._dump_rules.service_is_ready():
            self._question, self._question_due, self._asked_at = self._dump_rules.call_async(Trigger.Request()), False, time.monotonic()
            self.diagnostics.count("rule_model_questions")

    def _take(self, intake: Intake) -> None:
        for error in intake.rejected:
            self.diagnostics.reject(error, self._rules_topic)
        self._question_due |= intake.ask
        snapshot = intake.adopted
        if snapshot is not None:
            if self.diagnostics.values.get("rules_session") != snapshot.session:
                self.get_logger().info(f"rule sets from rule model session {snapshot.session} (its dump_rules answered for it), "
                                       f"version {snapshot.version}: {len(snapshot.model)} rules")
                self.diagnostics.values["rules_session"] = snapshot.session
            self.diagnostics.count("rule_snapshots_adopted")
            self.env.post(lambda: self.agent is not None and self.agent.set_world_model(snapshot.model))

    def _on_save(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        out = self.params["checkpoint_out"]
        if not out:
            response.success, response.message = False, "parameter checkpoint_out is empty: nowhere to save"
            return response
        done = threading.Event()
        self._in_agent_thread(lambda: (self.save(Path(out)), done.set()))
        response.success = done.wait(timeout=SAVE_WAIT_S)
        if response.success:
            response.message = CheckpointSaved(out, self._real_steps(), self._mode()).to_wire()
        else:
            response.message = f"agent thread did not reach a step within {SAVE_WAIT_S} s; not saved"
        return response

    def _in_agent_thread(self, work: Callable[[], Any]) -> None:
        if self.stopped or self.agent is None:
            work()
        else:
            self.env.post(work)

    # -- shared -------------------------------------------------------------------------------

    def save(self, directory: Path) -> None:
        if self.agent is not None:
            self.agent.save(directory, meta={"saved_by": "policy_node", "env_id": self.params["env_id"]})
            self.diagnostics.count("checkpoints_saved")

    def _real_steps(self) -> int:
        return int(self.agent.real_steps) if self.agent is not None else 0

    def _mode(self) -> str:
        if self.stopped:
            return "stopped"
        return self.agent.phase.value if self.agent is not None else "pretrain"

    def publish_status(self) -> None:
        if not self.context.ok():  # the final status of a shutdown has nowhere to go
            return
        agent, current = self.agent, self.replica.current
        returns = [] if agent is None else [float(r) for r in agent.episodes.returns[-RETURN_WINDOW:]]
        self._status.publish(String(data=PolicyStatus(
            self._mode(), self.params["env_id"], self._real_steps(), int(agent.imagined_steps) if agent else 0,
            int(agent.update_transitions) if agent else 0, len(agent.episodes.returns) if agent else 0,
            float(np.mean(returns)) if returns else None,
            None if current is None else current.version, self.replica.binding.session, self.novelty_seen,
        ).to_wire()))

    def close(self) -> None:
        """Stop the agent thread and save the checkpoint (SIGINT/SIGTERM path)."""
        self.env.stop()
        self._worker.join(timeout=SAVE_WAIT_S)
        self.env.close()
        if self.params["checkpoint_out"]:
            self.save(Path(self.params["checkpoint_out"]))


def main(args: list[str] | None = None) -> None:
    run_node(PolicyNode, args, threads=EXECUTOR_THREADS)


if __name__ == "__main__":
    main()
