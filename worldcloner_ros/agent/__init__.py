"""The neural half of WorldCloner: PPO policy, imagined env, real/imagined mixing, lifecycle.

Nothing here imports rclpy: policy_node drives :class:`WorldClonerAgent` over a ROS-backed
batch env with the same duck-typed interface as ``envs.NovGridBatch``.
"""

from worldcloner_ros.agent.imagined_env import ImaginedEnv, NoRuleChoice, StartState
from worldcloner_ros.agent.lifecycle import AdaptationConfig, Mode, Phase, StartStatePool, WorldClonerAgent
from worldcloner_ros.agent.policy import MiniGridCNN, PolicySnapshot, PPOConfig
from worldcloner_ros.agent.ppo import WorldClonerPPO, make_ppo
from worldcloner_ros.agent.vec_env import BatchVecEnv, ImaginedVecEnv, MixedVecEnv, imagined_copies

__all__ = [
    "AdaptationConfig",
    "BatchVecEnv",
    "ImaginedEnv",
    "ImaginedVecEnv",
    "MiniGridCNN",
    "MixedVecEnv",
    "Mode",
    "NoRuleChoice",
    "PPOConfig",
    "PolicySnapshot",
    "Phase",
    "StartState",
    "StartStatePool",
    "WorldClonerAgent",
    "WorldClonerPPO",
    "imagined_copies",
    "make_ppo",
]
