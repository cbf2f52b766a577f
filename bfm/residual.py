"""Residual learning of a new behaviour on the frozen BFM (paper V.D).

The BFM is frozen and driven in motion-tracking mode; a residual decoder pi(delta_a | s^{p,real}, z) is
trained with PPO (the proxy's configuration, asymmetric: the critic sees the privileged state) and the
final action is a + delta_a. Its last layer starts at zero, so the residual policy starts as the BFM.
The termination curriculum starts loose (ASAP) and tightens to a tolerance that grows with the clip's
length, since drift accumulates over long clips (the paper adjusts it per sequence length without giving
the rule; ours is base + per_second x duration, capped).

``base="none"`` is the comparison of the paper's side-salto figure: PPO from scratch on the same clip with
the same configuration, budget, critic and termination curriculum, but no BFM: the actor sees the real
proprioception and the clip's full goal instead of z, and its action is the whole action.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch
from rsl_rl.models import MLPModel
from tensordict import TensorDict

from bfm.checkpoints import deployable
from bfm.configs import RunConfig, from_dict, to_dict
from bfm.evaluation import evaluate, make_eval_env
from bfm.foundation.modes import mode_mask
from bfm.foundation.policy import ACTION_ANCHOR, BFMPolicy
from bfm.motion.library import MotionLibrary
from bfm.proxy.config import MiningConfig, PPOConfig
from bfm.proxy.trainer import ProxyTrainer
from bfm.proxy.vecenv import ProxyVecEnv
from bfm.robot import G1
from bfm.sim.env import EnvConfig, TrackingEnv
from bfm.sim.rewards import TerminationCurriculumConfig

CHECKPOINT_KIND = "bfm.residual"


@dataclasses.dataclass(frozen=True)
class ResidualTrainConfig:
    bfm_checkpoint: str = "checkpoints/bfm/bfm.pt"
    clip: str = ""  # a fetched clip's name or a clip file
    base: str = "bfm"  # "bfm": a residual on the frozen BFM; "none": PPO from scratch (the comparison)
    env: EnvConfig = EnvConfig(num_envs=64, termination_curriculum=TerminationCurriculumConfig(initial=1.0))
    ppo: PPOConfig = PPOConfig(init_noise_std=0.3, actor_hidden_dims=(256, 128), critic_hidden_dims=(512, 256, 128))
    mining: MiningConfig = MiningConfig(enabled=False)  # one clip: nothing to mine
    termination_base: float = 0.3  # m
    termination_per_second: float = 0.02  # m per second of clip
    termination_max: float = 0.6
    split: str = "train"  # unused (the library is the one clip); kept for the shared trainer
    run: RunConfig = RunConfig()
    curriculum_interval: int = 1
    normalizer_warmup_steps: int = 24
    # On the BFM the actor starts as a policy that already acts (a zero residual) and the critic untrained,
    # the proxy's init-from case: PPO iterations with the residual frozen while the critic alone learns at
    # critic_warmup_learning_rate, so the first updates do not follow the advantages of a random value
    # function. From scratch (base "none") the actor is untrained too, and there is no warm-up.
    critic_warmup_iterations: int = 50
    critic_warmup_learning_rate: float = 1.0e-3  # the critic's Adam rate during that warm-up
    # Iterations between evaluations of the clip (the residual policy from its start, randomisation off, one
    # world), each a row of evals.jsonl: the success and error curves against samples and the samples it took to
    # first track the clip to its end. 0: none.
    eval_interval: int = 25

    def termination_for(self, duration_s: float) -> float:
        return min(self.termination_base + self.termination_per_second * duration_s, self.termination_max)


class ResidualVecEnv(ProxyVecEnv):
    """Actor input [s^{p,real}, z]; critic input the privileged state; action delta_a on top of the BFM."""

    def __init__(self, env: TrackingEnv, bfm: BFMPolicy | None):
        super().__init__(env)
        self.bfm = bfm  # None: from scratch, the actor sees [s^{p,real}, goal] and acts alone
        self.mask = torch.as_tensor(mode_mask("tracking")).expand(env.num_envs, -1)
        self._base_action = None

    @torch.no_grad()
    def get_observations(self) -> TensorDict:
        proprio = self.env.real_proprio()
        goal = self.env.control_goal(rate=None if self.bfm is None else self.bfm.model.config.goal_rate_kind)
        if self.bfm is None:
            self._base_action = torch.zeros(self.num_envs, G1.num_joints)
            actor_input = torch.cat((proprio, goal), -1)
        else:
            mu, _ = self.bfm.model.encode_prior(proprio, goal, self.mask)
            self._base_action = self.bfm.model.decode(proprio, mu)
            actor_input = torch.cat((proprio, mu), -1)
        return TensorDict({"policy": actor_input, "critic": self.env.privileged_observation()},
                          batch_size=[self.num_envs])

    def step(self, actions: torch.Tensor):
        action = self._base_action + actions
        result = self.env.step_targets(self.env.action_to_target(action, ACTION_ANCHOR), action=actions)
        self.last_result = result
        return self.get_observations(), result.reward, result.done, {"time_outs": result.truncated}


def build_residual_actor(obs: TensorDict, ppo: PPOConfig, zero_init: bool = True) -> MLPModel:
    actor = MLPModel(obs, {"actor": ["policy"]}, "actor", G1.num_joints, hidden_dims=ppo.actor_hidden_dims,
                     activation=ppo.activation, obs_normalization=ppo.obs_normalization,
                     distribution_cfg={"class_name": "GaussianDistribution", "init_std": ppo.init_noise_std})
    if not zero_init:
        return actor
    last = [m for m in actor.mlp.modules() if isinstance(m, torch.nn.Linear)][-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    return actor


def resolve_clip_library(clip: str) -> MotionLibrary:
    from bfm.commands.motions_cmd import resolve_clip

    if not clip:
        raise ValueError("residual learning needs a clip (--config.clip NAME or a clip file)")
    return MotionLibrary.from_files([resolve_clip(clip)])


class ResidualTrainer(ProxyTrainer):
    checkpoint_kind = CHECKPOINT_KIND + ".train"

    def __init__(self, config: ResidualTrainConfig, log_dir: str | Path, library: MotionLibrary | None = None,
                 bfm: BFMPolicy | None = None):
        if config.base not in ("bfm", "none"):
            raise ValueError(f"base must be 'bfm' or 'none', got {config.base!r}")
        library = library if library is not None else resolve_clip_library(config.clip)
        final = config.termination_for(float(library.duration.max()))
        if config.base == "none":
            self.bfm = None
            env = dataclasses.replace(config.env, termination_distance=final)
        else:
            self.bfm = bfm if bfm is not None else BFMPolicy.load(config.bfm_checkpoint)
            for p in self.bfm.model.parameters():
                p.requires_grad_(False)
            bfm_env = self.bfm.config.env
            env = dataclasses.replace(config.env, termination_distance=final, action_anchor=bfm_env.action_anchor,
                                      action_scale=bfm_env.action_scale)
        super().__init__(dataclasses.replace(config, env=env), log_dir, library=library)
        if self.bfm is not None:
            self.critic_warmup_left = config.critic_warmup_iterations  # a resumed run restores its own count
        self._clip_eval_env: TrackingEnv | None = None  # built at the first evaluation

    def build_vec_env(self):
        return ResidualVecEnv(TrackingEnv(self.config.env, self.library), self.bfm)

    def build_models(self, obs):
        critic = MLPModel(obs, {"critic": ["critic"]}, "critic", 1, hidden_dims=self.config.ppo.critic_hidden_dims,
                          activation=self.config.ppo.activation, obs_normalization=self.config.ppo.obs_normalization)
        return build_residual_actor(obs, self.config.ppo, zero_init=self.bfm is not None), critic

    def policy(self) -> ResidualPolicy:
        obs = self.vec.get_observations()
        actor = build_residual_actor(obs, self.config.ppo, zero_init=self.bfm is not None)
        actor.load_state_dict(self.alg.get_policy().state_dict())
        return ResidualPolicy(self.bfm, actor, self.config, obs["policy"].shape[-1])

    def mine(self) -> None:  # one clip: nothing to reweight
        return None

    def end_iteration(self, mining, save_interval: int, target: int, last: bool = False) -> None:
        interval = self.config.eval_interval
        if interval > 0 and (self.iteration % interval == 0 or self.iteration == target or last):
            self.evaluate_clip()
        super().end_iteration(mining, save_interval, target, last)

    def evaluate_clip(self) -> dict:
        """The clip tracked by the current policy from its start, randomisation off; appended to evals.jsonl."""
        if self._clip_eval_env is None:
            self._clip_eval_env = make_eval_env(self.library, self.config.env, randomize=False)
        result = evaluate(self.policy(), self._clip_eval_env)
        row = {"iteration": self.iteration, "env_steps": self.env_steps, "success": result.success_rate,
               "tracked": result.tracked_share, "mpkpe_mm": result.mean("mpkpe")}
        with open(self.log_dir / "evals.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        self.writer.add_scalar("eval/success", row["success"], self.iteration)
        self.writer.add_scalar("eval/mpkpe_mm", row["mpkpe_mm"], self.iteration)
        return row


class ResidualPolicy:
    """The frozen BFM plus a trained residual: the evaluation runner's policy signature."""

    def __init__(self, bfm: BFMPolicy | None, actor: MLPModel, config: ResidualTrainConfig, obs_dim: int):
        self.bfm = bfm
        self.actor = actor.eval()
        self.config = config
        self.obs_dim = obs_dim

    @torch.no_grad()
    def delta(self, proprio: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        obs = TensorDict({"policy": torch.cat((proprio, z), -1)}, batch_size=[proprio.shape[0]])
        return self.actor(obs)

    @torch.no_grad()
    def __call__(self, env: TrackingEnv) -> torch.Tensor:
        proprio = env.real_proprio()
        goal = env.control_goal(rate=None if self.bfm is None else self.bfm.model.config.goal_rate_kind)
        if self.bfm is None:
            return env.action_to_target(self.delta(proprio, goal), ACTION_ANCHOR)
        mask = torch.as_tensor(mode_mask("tracking")).expand(env.num_envs, -1)
        mu, _ = self.bfm.model.encode_prior(proprio, goal, mask)
        action = self.bfm.model.decode(proprio, mu) + self.delta(proprio, mu)
        return env.action_to_target(action, ACTION_ANCHOR)

    def save(self, path: str | Path, card: dict | None = None) -> Path:
        """Self-contained: the BFM's weights and config travel with the residual."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        bfm = None if self.bfm is None else {
            "config": to_dict(deployable(self.bfm.config)), "model": self.bfm.model.state_dict(),
            "dims": {"proprio": self.bfm.model.proprio_dim, "privileged": self.bfm.model.privileged_dim,
                     "action": self.bfm.model.action_dim}}
        torch.save({"kind": CHECKPOINT_KIND, "format": 1, "config": to_dict(deployable(self.config)),
                    "obs_dim": self.obs_dim, "actor": self.actor.state_dict(), "card": card or {}, "bfm": bfm}, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> ResidualPolicy:
        from bfm.checkpoints import load_checkpoint
        from bfm.foundation.config import BFMTrainConfig
        from bfm.foundation.cvae import BFMCVAE, load_cvae_weights

        data = load_checkpoint(path, (CHECKPOINT_KIND,), "residual")
        bfm = None
        if data["bfm"] is not None:
            bfm_cfg = from_dict(BFMTrainConfig, data["bfm"]["config"])
            dims = data["bfm"]["dims"]
            model = BFMCVAE(dims["proprio"], dims["privileged"], dims["action"], bfm_cfg.cvae)
            load_cvae_weights(model, data["bfm"]["model"])
            bfm = BFMPolicy(model, bfm_cfg)
        config = from_dict(ResidualTrainConfig, data["config"])
        obs = TensorDict({"policy": torch.zeros(1, data["obs_dim"])}, batch_size=[1])
        actor = build_residual_actor(obs, config.ppo, zero_init=bfm is not None)
        actor.load_state_dict(data["actor"])
        return cls(bfm, actor, config, data["obs_dim"])
