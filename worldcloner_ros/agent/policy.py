"""The actor-critic: SB3 PPO with the MiniGrid CNN and MiniGrid-suggested hyperparameters.

Architecture (torch-ac / rl-starter-files, DESIGN.md section 4): conv 2x2 16 -> maxpool 2x2
-> conv 2x2 32 -> conv 2x2 64 -> 64-d embedding, then actor and critic heads of one 64-unit
tanh layer each. Observations are MiniGrid's raw (7, 7, 3) integer encoding, fed unscaled
(the observation space bounds it by the largest code, so SB3 does not treat it as an image).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecEnv
from torch import nn

from worldcloner_ros.envs import NUM_ACTIONS

#: Egocentric view: MiniGrid's agent_view_size x agent_view_size x (object, colour, state).
VIEW_SIZE = 7
OBS_CHANNELS = 3
#: Largest code in MiniGrid's encoding (object index 10 = agent); bounds the observation space.
MAX_ENCODING_CODE = 10
EMBEDDING_DIM = 64
HEAD_UNITS = 64


def observation_space() -> gym.spaces.Box:
    """The policy's observation space: MiniGrid's encoding, bounded by its largest code."""
    return gym.spaces.Box(0, MAX_ENCODING_CODE, (VIEW_SIZE, VIEW_SIZE, OBS_CHANNELS), np.uint8)


def action_space() -> gym.spaces.Discrete:
    return gym.spaces.Discrete(NUM_ACTIONS)


class MiniGridCNN(BaseFeaturesExtractor):
    """rl-starter-files image embedding: (N, 7, 7, 3) channels-last -> (N, 64)."""

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = EMBEDDING_DIM) -> None:
        super().__init__(observation_space, features_dim)
        channels = observation_space.shape[-1]
        self.net = nn.Sequential(
            nn.Conv2d(channels, 16, (2, 2)), nn.ReLU(), nn.MaxPool2d((2, 2)),
            nn.Conv2d(16, 32, (2, 2)), nn.ReLU(),
            nn.Conv2d(32, features_dim, (2, 2)), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            out = self.net(torch.zeros(1, channels, *observation_space.shape[:2]))
        if out.shape[1] != features_dim:
            raise ValueError(f"MiniGridCNN expects a {VIEW_SIZE}x{VIEW_SIZE} view; got {observation_space.shape} giving {out.shape[1]} features")

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.net(observations.permute(0, 3, 1, 2))


@dataclass
class PPOConfig:
    """PPO hyperparameters; defaults are the MiniGrid-suggested ones the paper used."""

    num_envs: int = 16  # parallel real env copies
    n_steps: int = 128  # steps per env copy per rollout
    n_epochs: int = 4
    batch_size: int = 256
    learning_rate: float = 1e-3
    gamma: float = 0.99
    gae_lambda: float = 0.95
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    clip_range: float = 0.2
    max_grad_norm: float = 0.5
    torch_threads: int = 1  # the machine's cores are shared; one thread per training process

    def ppo_kwargs(self) -> dict[str, Any]:
        keys = ("n_steps", "n_epochs", "batch_size", "learning_rate", "gamma", "gae_lambda", "ent_coef", "vf_coef", "clip_range", "max_grad_norm")
        return {k: getattr(self, k) for k in keys}

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def policy_kwargs() -> dict[str, Any]:
    return {
        "features_extractor_class": MiniGridCNN,
        "net_arch": {"pi": [HEAD_UNITS], "vf": [HEAD_UNITS]},
        "activation_fn": nn.Tanh,
        "normalize_images": False,
    }


def make_ppo(env: VecEnv, config: PPOConfig, seed: int | None = None) -> PPO:
    """A fresh PPO on ``env`` (whose num_envs must equal ``config.num_envs``)."""
    if env.num_envs != config.num_envs:
        raise ValueError(f"PPO config expects {config.num_envs} env copies, the env has {env.num_envs}")
    torch.set_num_threads(config.torch_threads)
    return PPO("MlpPolicy", env, policy_kwargs=policy_kwargs(), seed=seed, device="cpu", verbose=0, **config.ppo_kwargs())
