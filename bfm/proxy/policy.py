"""The trained proxy agent as an inference object: privileged observation -> action -> joint targets."""

from __future__ import annotations

from pathlib import Path

import torch
from rsl_rl.models import MLPModel
from tensordict import TensorDict

from bfm.configs import from_dict
from bfm.proxy.config import PPOConfig, ProxyTrainConfig
from bfm.robot import G1
from bfm.sim.env import TrackingEnv

CHECKPOINT_KIND = "bfm.proxy"
LEARNER_KIND = "bfm.proxy.learner"
# What a learner file (or a policy card) carries of the run's progress, restored by --init-from.
LEARNER_COUNTERS = ("curriculum_scale", "termination_distance", "iteration", "env_steps", "wall_time")


def learner_file_for(policy_path: str | Path) -> Path:
    """Where the learner state of a policy file lives: beside it, ``proxy.pt`` -> ``proxy_learner.pt``."""
    policy_path = Path(policy_path)
    return policy_path.with_name(policy_path.stem + "_learner.pt")


def learner_state_from(critic_state: dict, learning_rate: float, curriculum_scale: float, termination_distance: float,
                       iteration: int, env_steps: int, wall_time: float, actor_fingerprint: str) -> dict:
    """The small file that lets ``--init-from`` continue training as if resumed: the critic (in float16,
    1.5 MB; its normaliser statistics stay float32), learning rate, curricula and counters. Adam's moments
    and the mining state are left out (3x the size; mining re-learns its weights in a few evaluations)."""
    critic = {k: (v.to(torch.float16) if v.is_floating_point() and "normalizer" not in k else v.clone())
              for k, v in critic_state.items()}
    return {"kind": LEARNER_KIND, "format": 1, "critic": critic, "learning_rate": float(learning_rate),
            "curriculum_scale": float(curriculum_scale), "termination_distance": float(termination_distance),
            "iteration": int(iteration), "env_steps": int(env_steps), "wall_time": float(wall_time),
            "actor_fingerprint": actor_fingerprint}


def build_actor(obs_dim: int, ppo: PPOConfig) -> MLPModel:
    obs = TensorDict({"policy": torch.zeros(1, obs_dim)}, batch_size=[1])
    return MLPModel(
        obs, {"actor": ["policy"]}, "actor", G1.num_joints, hidden_dims=ppo.actor_hidden_dims,
        activation=ppo.activation, obs_normalization=ppo.obs_normalization,
        distribution_cfg={"class_name": "GaussianDistribution", "init_std": ppo.init_noise_std},
    )


def build_critic(obs_dim: int, ppo: PPOConfig) -> MLPModel:
    obs = TensorDict({"policy": torch.zeros(1, obs_dim)}, batch_size=[1])
    return MLPModel(obs, {"critic": ["policy"]}, "critic", 1, hidden_dims=ppo.critic_hidden_dims,
                    activation=ppo.activation, obs_normalization=ppo.obs_normalization)


class ProxyPolicy:
    """Deterministic (mean) actions of a trained proxy actor."""

    def __init__(self, actor: MLPModel, config: ProxyTrainConfig, obs_dim: int):
        self.actor = actor.eval()
        self.config = config
        self.obs_dim = obs_dim

    @torch.no_grad()
    def act(self, privileged_obs: torch.Tensor) -> torch.Tensor:
        if privileged_obs.shape[-1] != self.obs_dim:
            raise ValueError(f"proxy expects observations of size {self.obs_dim}, got {privileged_obs.shape[-1]}")
        obs = TensorDict({"policy": privileged_obs}, batch_size=[privileged_obs.shape[0]])
        return self.actor(obs)

    def __call__(self, env: TrackingEnv) -> torch.Tensor:
        """Joint targets for the env's current state (the evaluation runner's policy signature)."""
        return env.action_to_target(self.act(env.privileged_observation()))

    @property
    def fingerprint(self) -> str:
        """Content hash of the actor's weights (normaliser included)."""
        from bfm.checkpoints import weights_fingerprint

        return weights_fingerprint(self.actor.state_dict())

    def save(self, path: str | Path, card: dict | None = None) -> Path:
        """A small deployable file: actor weights (with its normaliser) and the config that made it."""
        from bfm.checkpoints import save_policy_file

        return save_policy_file(path, CHECKPOINT_KIND, self.config, card, obs_dim=self.obs_dim,
                                actor=self.actor.state_dict())

    @classmethod
    def load(cls, path: str | Path) -> ProxyPolicy:
        from bfm.checkpoints import load_checkpoint

        return cls.from_data(load_checkpoint(path, (CHECKPOINT_KIND, CHECKPOINT_KIND + ".train"), "proxy"))

    @classmethod
    def from_data(cls, data: dict) -> ProxyPolicy:
        """From a loaded policy file or training checkpoint (one read when the caller needs more of it)."""
        config = from_dict(ProxyTrainConfig, data["config"])
        actor = build_actor(data["obs_dim"], config.ppo)
        state = data["actor"] if "actor" in data else data["alg"]["actor_state_dict"]
        actor.load_state_dict(state)
        return cls(actor, config, data["obs_dim"])
