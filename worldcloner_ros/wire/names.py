"""Default node names, namespace, topic and service names (DESIGN.md section 6).

Relative names resolve under the node namespace (default ``/worldcloner``), and ``~/`` names
under the node itself, so ``--ros-args -r __ns:=/robot1`` or per-name remapping move them.
"""

NAMESPACE = "/worldcloner"
ENV_NODE = "env"
RULE_MODEL_NODE = "rule_model"
POLICY_NODE = "policy"
RECORDER_NODE = "recorder"

TRANSITIONS = "env/transitions"
ACTIONS = "policy/actions"
NOVELTY = "novelty"
RULES = "rules"
EPISODES = "episodes"
IMAGE = "env/image"
POLICY_STATUS = "policy/status"
DIAGNOSTICS = "/diagnostics"

INJECT_NOVELTY = "env/inject_novelty"
RESET = "env/reset"
DUMP_RULES = "rule_model/dump_rules"
SET_LEARNING = "rule_model/set_learning"
SAVE_CHECKPOINT = "policy/save_checkpoint"
