"""PPO training of the proxy agent on rsl-rl's PPO, with the curriculum, mining, logs and resumable checkpoints."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from rsl_rl.algorithms import PPO
from rsl_rl.storage import RolloutStorage
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from bfm.checkpoints import RunFolder, keep_best, load_checkpoint, save_rotating
from bfm.configs import from_dict, to_dict
from bfm.evaluation import evaluate, make_eval_env
from bfm.motion.library import MotionLibrary, acceptance_clips
from bfm.proxy.config import NETWORK_FIELDS, ProxyTrainConfig, mixed_precision_enabled
from bfm.proxy.mining import HardNegativeMiner
from bfm.proxy.policy import (
    CHECKPOINT_KIND,
    LEARNER_COUNTERS,
    LEARNER_KIND,
    ProxyPolicy,
    build_actor,
    build_critic,
    learner_file_for,
)
from bfm.proxy.vecenv import ProxyVecEnv
from bfm.robot import G1
from bfm.sim.env import TrackingEnv, mean_link_distance


class ProxyTrainer(RunFolder):
    """PPO over a tracking env. Subclasses (residual learning) change the env view and the networks
    through ``build_vec_env`` / ``build_models`` and reuse the loop, logging and checkpoints."""

    checkpoint_kind = CHECKPOINT_KIND + ".train"

    def __init__(self, config: ProxyTrainConfig, log_dir: str | Path, library: MotionLibrary | None = None):
        torch.set_num_threads(config.run.torch_threads)
        torch.manual_seed(config.run.seed)
        self.config = config
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.library = library if library is not None else MotionLibrary.from_split(config.split)
        mirrors = getattr(config, "mirror_clips", ())  # the subclasses' configs (scratch, residual) have none
        if mirrors:
            self.library = self.library.with_mirrors(mirrors)
        self.vec = self.build_vec_env()
        self.env = self.vec.env
        obs = self.vec.get_observations()
        self.obs_dim = obs["policy"].shape[-1]
        ppo = config.ppo
        storage = RolloutStorage("rl", self.env.num_envs, ppo.num_steps_per_env, obs, [G1.num_joints], "cpu")
        actor, critic = self.build_models(obs)
        self.alg = PPO(
            actor, critic, storage,
            num_learning_epochs=ppo.num_learning_epochs, num_mini_batches=ppo.num_mini_batches,
            clip_param=ppo.clip_param, gamma=ppo.gamma, lam=ppo.lam, value_loss_coef=ppo.value_loss_coef,
            entropy_coef=ppo.entropy_coef, learning_rate=ppo.learning_rate, max_grad_norm=ppo.max_grad_norm,
            schedule=ppo.schedule, desired_kl=ppo.desired_kl, device="cpu",
            use_mixed_precision=mixed_precision_enabled(ppo.mixed_precision),
        )
        self.miner = HardNegativeMiner(config.mining, self.library)
        self._eval_env: TrackingEnv | None = None
        self.iteration = 0
        self.env_steps = 0
        self.wall_time = 0.0
        self.critic_warmup_left = 0  # set by init_actor_from when the critic starts untrained
        self.writer = SummaryWriter(str(self.log_dir / "tb"))
        self._episode_return = torch.zeros(self.env.num_envs)
        self._finished_returns: list[float] = []
        self._link_distance: list[float] = []
        self._pushes = 0  # pushes met in the last collection

    def build_vec_env(self):
        return ProxyVecEnv(TrackingEnv(self.config.env, self.library))

    def build_models(self, obs):
        return build_actor(self.obs_dim, self.config.ppo), build_critic(self.obs_dim, self.config.ppo)

    # --- checkpoints ------------------------------------------------------------------------------
    def save(self) -> Path:
        return save_rotating(self.checkpoint_state(), self.checkpoint_dir, self.iteration)

    def checkpoint_state(self) -> dict:
        return {
            "kind": self.checkpoint_kind, "format": 1, "config": to_dict(self.config), "obs_dim": self.obs_dim,
            "iteration": self.iteration, "env_steps": self.env_steps, "wall_time": self.wall_time,
            "alg": self.alg.save(), "learning_rate": self.alg.learning_rate, "miner": self.miner.state_dict(),
            "curriculum_scale": self.env.curriculum.scale, "termination_distance": self.env.termination.distance,
            "critic_warmup_left": self.critic_warmup_left, "torch_rng": torch.get_rng_state(),
            "env_rng": self.env.generator.get_state(), "randomizer_rng": self.env.randomizer.rng.bit_generator.state,
            **self.extra_state(),
        }

    def keep_if_best(self, result) -> Path | None:
        """Keep this iteration's checkpoint under checkpoints/best/ if its mining evaluation tracked as
        many acceptance clips as the kept ones (``keep_best``): the sum over them of the share of their
        worlds tracked, a whole number with one world per clip."""
        keep = getattr(self.config, "keep_best", 0)  # trainers on other configs (scratch baseline) keep none
        if keep <= 0:
            return None
        accepted = acceptance_clips()
        score = sum(c.success for c in result.clips if c.clip in accepted)
        return keep_best(self.checkpoint_state(), self.checkpoint_dir / "best", self.iteration, score, keep)

    def load(self, path: str | Path) -> None:
        state = torch.load(path, map_location="cpu", weights_only=False)
        if state.get("kind") != self.checkpoint_kind:
            raise ValueError(f"{path} is not a {self.checkpoint_kind} checkpoint")
        saved = from_dict(type(self.config), state["config"])
        if (any(getattr(saved.ppo, f) != getattr(self.config.ppo, f) for f in NETWORK_FIELDS)
                or state["obs_dim"] != self.obs_dim):
            raise ValueError("the checkpoint's network config differs from this run's; resume with its config")
        self.restore_learner(state)
        self.miner.load_state_dict(state["miner"])
        self.iteration, self.env_steps, self.wall_time = state["iteration"], state["env_steps"], state["wall_time"]
        self.critic_warmup_left = state.get("critic_warmup_left", 0)
        torch.set_rng_state(state["torch_rng"])
        self.env.generator.set_state(state["env_rng"])
        self.env.randomizer.rng.bit_generator.state = state["randomizer_rng"]
        self.load_extra_state(state)

    def restore_learner(self, state: dict) -> None:
        """What a checkpoint holds of the learner itself (networks, Adam, learning rate, penalty curriculum,
        termination distance), without the clip-specific mining state: also for continuing on other clips."""
        self.alg.load(state["alg"], None, strict=True)
        self.set_learning_rate(state["learning_rate"])
        self.env.curriculum.scale = state["curriculum_scale"]
        self.env.termination.distance = state.get("termination_distance", self.env.termination.distance)

    def set_learning_rate(self, lr: float) -> None:
        self.alg.learning_rate = lr
        for group in self.alg.optimizer.param_groups:
            group["lr"] = lr

    # Subclasses with more training state (mask curricula) save and restore it through these.
    def extra_state(self) -> dict:
        return {}

    def load_extra_state(self, state: dict) -> None:
        return None

    def on_iteration_end(self, episode_lengths: list) -> None:
        return None

    def init_actor_from(self, path: str | Path) -> str:
        """Warm-start from a policy file, for continuing training when only the small committed files
        survived: the actor (weights and observation normaliser) always; the critic, learning rate, curricula
        and the iteration / sample / wall-time counters from its learner file (``learner_file_for``) when
        that exists. Without one the critic starts untrained and the actor is frozen for
        ``critic_warmup_iterations`` while it learns. Adam and the mining state always start fresh (every
        clip is evaluated again, filtered ones included). Returns what was restored, for the log."""
        data = load_checkpoint(path, (CHECKPOINT_KIND,), "proxy policy")
        policy = ProxyPolicy.from_data(data)
        if policy.obs_dim != self.obs_dim or policy.config.ppo.actor_hidden_dims != self.config.ppo.actor_hidden_dims:
            raise ValueError(f"{path}: its actor shape differs from this run's")
        self.alg.get_policy().load_state_dict(policy.actor.state_dict())
        self.config_init_from = str(path)
        card = data.get("card", {})
        learner_path = learner_file_for(path)
        if learner_path.exists():
            learner = load_checkpoint(learner_path, (LEARNER_KIND,), "proxy learner")
            if learner.get("actor_fingerprint") != policy.fingerprint:
                raise ValueError(f"{learner_path} was written with another actor than {path}")
            self.alg.critic.load_state_dict({k: v.float() for k, v in learner["critic"].items()})
            self.set_learning_rate(learner["learning_rate"])
            card = {**card, **{k: learner[k] for k in LEARNER_COUNTERS}}
            restored = f"actor and critic from {path} and {learner_path.name}"
        else:
            critic_norm = getattr(self.alg.critic, "obs_normalizer", None)
            if critic_norm is not None and hasattr(critic_norm, "_mean"):
                critic_norm.load_state_dict(policy.actor.obs_normalizer.state_dict())
            self.critic_warmup_left = self.config.critic_warmup_iterations
            restored = (f"actor from {path}; no {learner_path.name}, so the critic starts untrained "
                        f"({self.critic_warmup_left} warm-up iterations with the actor frozen)")
        self.env.curriculum.scale = card.get("curriculum_scale", self.env.curriculum.scale)
        self.env.termination.distance = card.get("termination_distance", self.env.termination.distance)
        self.iteration = int(card.get("iteration", 0))
        self.env_steps = int(card.get("env_steps", 0))
        self.wall_time = float(card.get("wall_time", 0.0))
        return restored

    def policy(self) -> ProxyPolicy:
        actor = build_actor(self.obs_dim, self.config.ppo)
        actor.load_state_dict(self.alg.get_policy().state_dict())
        return ProxyPolicy(actor, self.config, self.obs_dim)

    # --- training ---------------------------------------------------------------------------------
    def _collect(self, obs):
        steps = self.config.ppo.num_steps_per_env
        t_env = 0.0
        # no_grad rather than inference_mode: tensors the env creates here stay usable outside it.
        with torch.no_grad():
            for _ in range(steps):
                with self.config.run.inference():
                    actions = self.alg.act(obs)
                t0 = time.perf_counter()
                obs, rewards, dones, extras = self.vec.step(actions)
                t_env += time.perf_counter() - t0
                self.alg.process_env_step(obs, rewards, dones, extras)
                self._episode_return += rewards
                result = self.vec.last_result
                self._link_distance.append(float(mean_link_distance(result.robot, result.ref).mean()))
                if dones.any():
                    done_idx = torch.nonzero(dones).squeeze(-1)
                    self._finished_returns.extend(self._episode_return[done_idx].tolist())
                    self._episode_return[done_idx] = 0.0
            self.alg.compute_returns(obs)
        return obs, t_env

    def warm_normalizers(self) -> None:
        """Seed the observation normaliser from zero-action rollouts, so the first update does not see
        the jump from identity normalisation to real statistics."""
        obs_seen = []
        zeros = torch.zeros(self.env.num_envs, G1.num_joints)
        for _ in range(self.config.normalizer_warmup_steps):
            obs, *_ = self.vec.step(zeros)
            obs_seen.append(obs)
        td = torch.cat(obs_seen)  # TensorDicts of every observation group
        self.alg.actor.update_normalization(td)
        self.alg.critic.update_normalization(td)
        self.env.reset()

    def train(self, iterations: int, progress: bool = True) -> None:
        cfg = self.config
        if self.iteration == 0 and cfg.normalizer_warmup_steps > 0 and not getattr(self, "config_init_from", None):
            self.warm_normalizers()
        obs = self.vec.get_observations()
        target = min(self.iteration + iterations, cfg.run.max_iterations)
        bar = tqdm(total=target - self.iteration, desc="proxy PPO", disable=not progress, dynamic_ncols=True)
        while self.iteration < target and not cfg.run.out_of_time(self.wall_time):
            start = time.perf_counter()
            lengths_before = len(self.env.finished_episode_steps)
            pushes_before = self.env.pushes_applied
            obs, t_env = self._collect(obs)
            self._pushes = self.env.pushes_applied - pushes_before
            episode_lengths = list(self.env.finished_episode_steps[lengths_before:])
            t_collect = time.perf_counter() - start
            torch.set_num_threads(cfg.run.update_threads)
            losses = self._update()
            torch.set_num_threads(cfg.run.torch_threads)
            t_learn = time.perf_counter() - start - t_collect
            self.iteration += 1
            self.env_steps += self.env.num_envs * cfg.ppo.num_steps_per_env
            self.on_iteration_end(episode_lengths)
            if self.iteration % cfg.curriculum_interval == 0:
                self.env.update_curriculum()
            elapsed = time.perf_counter() - start
            self.wall_time += elapsed
            stats = self._log(losses, episode_lengths, t_env, t_collect, t_learn, elapsed)
            bar.update(1)
            bar.set_postfix(rew=f"{stats['reward']:.2f}", len=f"{stats['episode_length']:.0f}",
                            fps=f"{stats['fps']:.0f}", lr=f"{self.alg.learning_rate:.1e}")
            self.end_iteration(cfg.mining, cfg.run.save_interval, target, last=cfg.run.out_of_time(self.wall_time))
        bar.close()

    def _update(self) -> dict:
        if self.critic_warmup_left <= 0:
            return self.alg.update()[0]
        # Critic warm-up: the actor's parameters get no gradient (Adam skips them), the rate is the
        # warm-up's and fixed; the actor's rate and schedule come back afterwards.
        actor_params = list(self.alg.get_policy().parameters())
        rate, schedule = self.alg.learning_rate, self.alg.schedule
        for param in actor_params:
            param.requires_grad_(False)
        self.set_learning_rate(self.config.critic_warmup_learning_rate)
        self.alg.schedule = "fixed"
        try:
            losses = self.alg.update()[0]
        finally:
            for param in actor_params:
                param.requires_grad_(True)
            self.alg.schedule = schedule
            self.set_learning_rate(rate)
        self.critic_warmup_left -= 1
        return losses

    def _log(self, losses, episode_lengths, t_env, t_collect, t_learn, elapsed) -> dict:
        returns = self._finished_returns or [float("nan")]
        self._finished_returns = []
        link_distance = self._link_distance
        self._link_distance = []
        samples = self.env.num_envs * self.config.ppo.num_steps_per_env
        stats = {
            "iteration": self.iteration, "env_steps": self.env_steps, "wall_time": self.wall_time,
            "reward": float(np.mean(returns)) / max(float(np.mean(episode_lengths)) if episode_lengths else 1.0, 1.0),
            "episode_return": float(np.mean(returns)),
            "episode_length": float(np.mean(episode_lengths)) if episode_lengths else float("nan"),
            "mean_link_distance_mm": 1000.0 * float(np.mean(link_distance)) if link_distance else float("nan"),
            "termination_distance": self.env.termination.distance,
            # How often training met a push, per minute of simulated time (Table II's rate is 6-12).
            "pushes_per_min": self._pushes / (samples * self.env.dt / 60.0),
            "fps": samples / elapsed, "time_env_share": t_env / elapsed, "time_learn_share": t_learn / elapsed,
            "learning_rate": self.alg.learning_rate, "curriculum_scale": self.env.curriculum.scale,
            "action_std": float(self.alg.get_policy().distribution.std_param.detach().mean()),
            **{f"loss/{k}": float(v) for k, v in losses.items()},
        }
        result = self.vec.last_result
        if result is not None:
            for name, value in result.reward_terms.items():
                stats[f"reward_terms/{name}"] = float(value.mean())
        for key, value in stats.items():
            if key not in ("iteration",) and np.isfinite(value):
                self.writer.add_scalar(key if "/" in key else f"train/{key}", value, self.iteration)
        with open(self.log_dir / "progress.jsonl", "a") as f:
            f.write(json.dumps(stats) + "\n")
        return stats

    @property
    def eval_env(self) -> TrackingEnv:
        if self._eval_env is None:
            self._eval_env = make_eval_env(self.library, self.config.env, randomize=True,
                                           repeats=self.config.mining.eval_repeats, seed=self.config.run.seed + 7)
        return self._eval_env

    def mine(self) -> None:
        """Evaluate every training clip and update the sampling weights (and filters)."""
        result = evaluate(self.policy(), self.eval_env, repeats=self.config.mining.eval_repeats,
                          max_seconds=self.config.mining.max_eval_seconds)
        new = self.miner.update(result, self.iteration)
        self.writer.add_scalar("mining/success_rate", self.miner.history[-1]["success_rate"], self.iteration)
        self.writer.add_scalar("mining/mpkpe_mm", result.mean("mpkpe"), self.iteration)
        with open(self.log_dir / "mining.jsonl", "a") as f:
            f.write(json.dumps({**self.miner.history[-1], "eval": result.to_dict()}) + "\n")
        kept = self.keep_if_best(result)
        if new or self.miner.filtered:
            (self.log_dir / "filtered_clips.json").write_text(
                json.dumps([dataclasses.asdict(f) for f in self.miner.filtered], indent=2))
        tqdm.write(f"[mining it {self.iteration}] success {self.miner.history[-1]['success_rate']:.2f}, "
                   f"MPKPE {result.mean('mpkpe'):.1f} mm, failed {len(self.miner.history[-1]['failed'])}"
                   + (f", filtered {[f.clip for f in new]}" if new else "")
                   + (f", kept {kept.relative_to(self.log_dir)}" if kept else ""))
