"""The tracking environment seen through rsl-rl's VecEnv interface (privileged observations)."""

from __future__ import annotations

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from bfm.robot import G1
from bfm.sim.env import TrackingEnv


class ProxyVecEnv(VecEnv):
    def __init__(self, env: TrackingEnv):
        self.env = env
        self.num_envs = env.num_envs
        self.num_actions = G1.num_joints
        self.device = env.device
        self.cfg = env.cfg
        self.max_episode_length = int(round(env.cfg.max_episode_s / env.dt))
        self.last_result = None

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return self.env.episode_steps

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        self.env.episode_steps[:] = value

    def get_observations(self) -> TensorDict:
        return TensorDict({"policy": self.env.privileged_observation()}, batch_size=[self.num_envs])

    def step(self, actions: torch.Tensor):
        result = self.env.step(actions)
        self.last_result = result
        extras = {"time_outs": result.truncated}
        return self.get_observations(), result.reward, result.done, extras
