"""Baseline "BFM (RL from scratch)" of the paper's tables: the BFM's CVAE trained by PPO on the tracking
reward instead of distilled from the proxy.

Same architecture, masks, mask curriculum, observations and randomisation as the BFM; only the learning
signal differs. The paper does not say how its RL baseline handles the latent; we choose the simplest
consistent reading: the action mean is D(s^{p,real}, mu_q) with mu_q = mu_rho + encoder residual (the
deterministic path of the BFM's posterior), PPO's Gaussian noise explores around it, and lambda_KL * KL(q ||
rho) is added to the loss so the prior learns to carry what the encoder sees, exactly as in distillation.
Deployment (and evaluation) then uses the prior mean, like the BFM.

rsl-rl's PPO has no hook for an extra loss term, so the actor reports its entropy as H - (lambda_KL /
c_ent) * KL: PPO's entropy term, c_ent * (-entropy), then adds exactly lambda_KL * KL to the loss (this needs
c_ent > 0). Actions are absolute joint targets around the default pose (the BFM's parameterisation: a
deployed policy has no reference to anchor on); the critic sees the privileged state (asymmetric PPO).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
from rsl_rl.models import MLPModel
from tensordict import TensorDict

from bfm.configs import RunConfig
from bfm.foundation.config import BFMTrainConfig, MaskCurriculumConfig
from bfm.foundation.cvae import BFMCVAE, CVAEConfig, gaussian_kl
from bfm.foundation.masks import MaskCurriculum
from bfm.foundation.policy import ACTION_ANCHOR, BFMPolicy
from bfm.motion.library import MotionLibrary
from bfm.proxy.config import MiningConfig, PPOConfig
from bfm.proxy.trainer import ProxyTrainer
from bfm.proxy.vecenv import ProxyVecEnv
from bfm.robot import G1
from bfm.sim.env import EnvConfig, TrackingEnv

CHECKPOINT_KIND = "bfm.scratch"


@dataclasses.dataclass(frozen=True)
class ScratchTrainConfig:
    env: EnvConfig = EnvConfig(num_envs=256, action_anchor="default")
    cvae: CVAEConfig = CVAEConfig()
    ppo: PPOConfig = PPOConfig()
    masks: MaskCurriculumConfig = MaskCurriculumConfig()
    kl_weight: float = 0.01  # lambda_KL, as for the distilled BFM
    mining: MiningConfig = MiningConfig()
    split: str = "train"
    run: RunConfig = RunConfig()
    curriculum_interval: int = 1
    normalizer_warmup_steps: int = 24  # seeds the CVAE's own normalisers (then updated after each PPO update)


class ObsLayout:
    """Slices of the actor's flat input: real proprioception, goal, element mask, privileged state."""

    def __init__(self, proprio: int, goal: int, elements: int, privileged: int):
        edges = np.cumsum([0, proprio, goal, elements, privileged])
        self.proprio, self.goal, self.mask, self.privileged = (
            slice(int(a), int(b)) for a, b in zip(edges, edges[1:], strict=False))
        self.dim = int(edges[-1])

    def split(self, x: torch.Tensor):
        return x[..., self.proprio], x[..., self.goal], x[..., self.mask] > 0.5, x[..., self.privileged]


class CVAEPolicyNet(torch.nn.Module):
    """The CVAE as PPO's mean-action network: D(s, mu_rho + encoder residual); keeps the batch's KL(q || rho)."""

    def __init__(self, model: BFMCVAE, layout: ObsLayout):
        super().__init__()
        self.model = model
        self.layout = layout
        self.last_kl: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        proprio, goal, mask, privileged = self.layout.split(x)
        mu_p, sigma_p = self.model.encode_prior(proprio, goal, mask)
        mu_q, sigma_q = self.model.encode_posterior(privileged, mask, mu_p)
        self.last_kl = gaussian_kl(mu_q.float(), sigma_q.float(), mu_p.float(), sigma_p.float())
        return self.model.decode(proprio, mu_q)


class CVAEActor(MLPModel):
    def __init__(self, obs: TensorDict, model: BFMCVAE, layout: ObsLayout, ppo: PPOConfig, kl_weight: float):
        if ppo.entropy_coef <= 0:
            raise ValueError("the RL-from-scratch BFM adds its KL term through PPO's entropy term: entropy_coef > 0")
        super().__init__(obs, {"actor": ["policy"]}, "actor", G1.num_joints, hidden_dims=(8,),
                         activation=ppo.activation, obs_normalization=False,
                         distribution_cfg={"class_name": "GaussianDistribution", "init_std": ppo.init_noise_std})
        self.mlp = CVAEPolicyNet(model, layout)  # replaces the placeholder MLP
        self.kl_factor = kl_weight / ppo.entropy_coef

    @property
    def output_entropy(self) -> torch.Tensor:
        kl = self.mlp.last_kl
        return self.distribution.entropy - self.kl_factor * kl.reshape(self.distribution.entropy.shape)

    def update_normalization(self, obs: TensorDict) -> None:
        proprio, goal, _, privileged = self.mlp.layout.split(obs["policy"])
        self.mlp.model.update_normalizers(proprio, goal, privileged)


class ScratchVecEnv(ProxyVecEnv):
    """Actor input [s^{p,real}, goal, mask, s^{p,sim}+goal]; masks drawn per episode as for the BFM."""

    def __init__(self, env: TrackingEnv, curriculum: MaskCurriculum, generator: torch.Generator):
        super().__init__(env)
        self.curriculum = curriculum
        self.generator = generator
        self.masks = curriculum.sample(env.num_envs, env.interface, generator)

    def get_observations(self) -> TensorDict:
        e = self.env
        privileged = e.privileged_observation()
        flat = torch.cat((e.real_proprio(), e.control_goal(), self.masks.float(), privileged), -1)
        return TensorDict({"policy": flat, "critic": privileged}, batch_size=[self.num_envs])

    def step(self, actions: torch.Tensor):
        result = self.env.step_targets(self.env.action_to_target(actions, ACTION_ANCHOR), action=actions)
        self.last_result = result
        if result.done.any():
            done = torch.nonzero(result.done).squeeze(-1)
            self.masks[done] = self.curriculum.sample(len(done), self.env.interface, self.generator)
        return self.get_observations(), result.reward, result.done, {"time_outs": result.truncated}


class ScratchTrainer(ProxyTrainer):
    checkpoint_kind = CHECKPOINT_KIND + ".train"

    def __init__(self, config: ScratchTrainConfig, log_dir: str | Path, library: MotionLibrary | None = None):
        self.masks_curriculum = MaskCurriculum(config.masks)
        self.mask_generator = torch.Generator().manual_seed(config.run.seed + 1)
        super().__init__(config, log_dir, library=library)

    def build_vec_env(self):
        return ScratchVecEnv(TrackingEnv(self.config.env, self.library), self.masks_curriculum, self.mask_generator)

    def build_models(self, obs):
        e = self.env
        layout = ObsLayout(e.real_proprio_dim, e.interface.goal_dim, e.interface.num_elements, e.privileged_dim)
        model = BFMCVAE(e.real_proprio_dim, e.privileged_dim, G1.num_joints, self.config.cvae)
        actor = CVAEActor(obs, model, layout, self.config.ppo, self.config.kl_weight)
        ppo = self.config.ppo
        critic = MLPModel(obs, {"critic": ["critic"]}, "critic", 1, hidden_dims=ppo.critic_hidden_dims,
                          activation=ppo.activation, obs_normalization=ppo.obs_normalization)
        return actor, critic

    def on_iteration_end(self, episode_lengths: list[int]) -> None:
        if episode_lengths:
            self.masks_curriculum.update(float(np.mean(episode_lengths)))

    def extra_state(self) -> dict:
        return {"mask_p": self.masks_curriculum.p, "masks": self.vec.masks.clone(),
                "mask_generator": self.mask_generator.get_state()}

    def load_extra_state(self, state: dict) -> None:
        self.masks_curriculum.p = state["mask_p"]
        self.vec.masks[:] = state["masks"]
        self.mask_generator.set_state(state["mask_generator"])

    def bfm_config(self) -> BFMTrainConfig:
        c = self.config
        return BFMTrainConfig(env=c.env, cvae=c.cvae, masks=c.masks, mining=c.mining, split=c.split,
                              run=RunConfig(seed=c.run.seed))

    def policy(self) -> BFMPolicy:
        """The trained CVAE as a BFM policy file (evaluated through its prior, like the distilled BFM)."""
        e = self.env
        model = BFMCVAE(e.real_proprio_dim, e.privileged_dim, G1.num_joints, self.config.cvae)
        model.load_state_dict(self.alg.get_policy().mlp.model.state_dict())
        return BFMPolicy(model, self.bfm_config())
