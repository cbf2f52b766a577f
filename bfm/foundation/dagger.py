"""Online distillation of the BFM from the proxy with DAgger under Bernoulli masks (paper IV.C, IV.E).

Each iteration rolls the current BFM out in the batched simulator (its action from z ~ q, the encoder's
posterior, as MaskedMimic does during online distillation), queries the frozen proxy at every visited state
for the reference action, then minimises ||a_hat - a||^2 + lambda_KL * KL(q || rho) over the batch. Every
element of a world's mask is drawn from Bernoulli(p) when its episode starts; p follows the mask
curriculum from 1.0 towards 0.5 once the mean episode length passes a threshold. A small share of
episodes gets the empty mask, so that rho(z | s, 0) - the unconditional prior behaviour modulation
extrapolates from - is trained too (classifier-free-guidance style; the paper does not say how).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from bfm import velocity_eval
from bfm.checkpoints import RunFolder, load_checkpoint, save_rotating
from bfm.configs import to_dict
from bfm.evaluation import evaluate, fallen, make_eval_env
from bfm.foundation.config import BFMTrainConfig
from bfm.foundation.cvae import BFMCVAE, FoldedBFM, gaussian_kl, load_cvae_weights
from bfm.foundation.masks import MaskCurriculum
from bfm.foundation.modes import mode_mask
from bfm.foundation.policy import ACTION_ANCHOR, CHECKPOINT_KIND, LEARNER_KIND, BFMPolicy, model_dims
from bfm.foundation.training_clips import added_clips, command_tracks, strided_clips
from bfm.goals import command_goals
from bfm.metrics import planar_velocity
from bfm.motion.clip import REACHING_MARK, TURNING_MARK
from bfm.motion.library import MotionLibrary, mined_weights
from bfm.motion.styles import STYLED_MARK
from bfm.motion.transitions import ENTRY_SUFFIX
from bfm.proxy.config import mixed_precision_enabled
from bfm.proxy.mining import HardNegativeMiner
from bfm.proxy.policy import ProxyPolicy
from bfm.robot import G1
from bfm.sim.env import TrackingEnv


class DAggerTrainer(RunFolder):
    def __init__(self, config: BFMTrainConfig, proxy_checkpoint: str | Path, log_dir: str | Path,
                 library: MotionLibrary | None = None):
        torch.set_num_threads(config.run.torch_threads)
        torch.manual_seed(config.run.seed)
        self.config = config
        self.proxy_checkpoint = str(proxy_checkpoint)
        self.proxy = ProxyPolicy.load(proxy_checkpoint)
        self.teacher = {"path": self.proxy_checkpoint, "fingerprint": self.proxy.fingerprint}
        # The teacher's actions only make sense with the action parameterisation it was trained with.
        penv = self.proxy.config.env
        env_cfg = dataclasses.replace(config.env, action_anchor=penv.action_anchor, action_scale=penv.action_scale)
        # The stored config says what was really used, so a saved BFM decodes its actions the same way.
        config = dataclasses.replace(config, env=env_cfg)
        self.config = config
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        # Hard-negative mining weighs the split's clips; the clips added to them (standing, standing
        # starts) get fixed shares of the episode starts.
        self.mined = library if library is not None else MotionLibrary.from_split(config.split)
        added, self.pinned_shares = added_clips(config, self.mined)
        self.library = MotionLibrary(self.mined.clips + added) if added else self.mined
        self.entries = torch.tensor([c.name.endswith(ENTRY_SUFFIX) for c in self.library.clips], dtype=torch.bool)
        self.library.from_start = self.entries.clone()
        self.turns = torch.tensor([c.name.startswith(TURNING_MARK) for c in self.library.clips], dtype=torch.bool)
        self.reaches = torch.tensor([c.name.startswith(REACHING_MARK) for c in self.library.clips], dtype=torch.bool)
        self.styled = torch.tensor([STYLED_MARK in c.name for c in self.library.clips], dtype=torch.bool)
        self.env = TrackingEnv(env_cfg, self.library)
        self.model = BFMCVAE(self.env.real_proprio_dim, self.env.privileged_dim, G1.num_joints, config.cvae)
        if not 0.0 <= config.dagger.ema_decay < 1.0:
            raise ValueError("ema_decay must be in [0, 1)")
        # the averaged weights the BFM deploys with (None: the trained ones)
        self.ema = copy.deepcopy(self.model).requires_grad_(False) if config.dagger.ema_decay > 0 else None
        # The velocity head in a group of its own at a fixed rate: a two-output read-out that starts at zero
        # learns in hundreds of steps there, where the networks' late rate (1e-4) would take thousands.
        head = set(self.model.velocity_head.parameters())
        # The goal-rate branch too, when there is one: it comes in at zero beside trained layers
        # (goal_rate_learning_rate).
        branch = {p for m in (self.model.goal_rate_in, self.model.goal_rate_skip) if m is not None
                  for p in m.parameters()}
        groups = [{"params": [p for p in self.model.parameters() if p not in head | branch]},
                  {"params": list(head), "lr": config.dagger.velocity_learning_rate}]
        if branch:
            groups.append({"params": [p for p in self.model.parameters() if p in branch],
                           "lr": config.dagger.goal_rate_learning_rate})
        self.optimizer = torch.optim.Adam(groups, lr=config.dagger.learning_rate_at(0))
        self.masks_curriculum = MaskCurriculum(config.masks)
        self._bf16 = mixed_precision_enabled(config.dagger.mixed_precision)
        self._bf16_rollout = mixed_precision_enabled(config.dagger.rollout_precision)
        self.generator = torch.Generator().manual_seed(config.run.seed + 1)
        self.masks = self._episode_masks(torch.arange(self.env.num_envs))
        if not 0.0 <= config.command_goal_prob <= 1.0:
            raise ValueError("command_goal_prob must be in [0, 1]")
        if not (config.entry_command_step_s >= 0 and config.entry_after_s >= 0 and config.command_hold_s >= 0):
            raise ValueError("entry_command_step_s, entry_after_s and command_hold_s must be at least 0")
        self.command_table, self.steady_clips = command_tracks(self.library, self.mined, config.command_goal_category,
                                                               config.command_window_s, config.entry_command_step_s,
                                                               config.command_hold_s)
        self.command_worlds = self._command_flags(torch.arange(self.env.num_envs))
        if config.command_switch_rate < 0:
            raise ValueError("command_switch_rate must be at least 0")
        if not 0.0 <= config.turning_locomotion_prob <= 1.0:
            raise ValueError("turning_locomotion_prob must be in [0, 1]")
        if not 0.0 <= config.reaching_vr_prob <= 1.0:
            raise ValueError("reaching_vr_prob must be in [0, 1]")
        if not 0.0 <= config.dagger.prior_rollout_fraction <= 1.0:
            raise ValueError("prior_rollout_fraction must be in [0, 1]")
        if config.dagger.prior_path_weight < 0 or config.dagger.velocity_weight < 0:
            raise ValueError("prior_path_weight and velocity_weight must be at least 0")
        if (config.dagger.reference_lead_s < 0 or min(config.dagger.reference_lead_max) < 0
                or config.dagger.reference_yaw_lead_s < 0
                or config.dagger.reference_velocity_smoothing_s < 0):
            raise ValueError("reference_lead_s, reference_yaw_lead_s, reference_lead_max and "
                             "reference_velocity_smoothing_s must be at least 0")
        rephase = (config.dagger.reference_rephase_s, config.dagger.reference_rephase_max_s)
        if not all(math.isfinite(t) and t >= 0 for t in rephase):
            raise ValueError(f"reference_rephase_s and reference_rephase_max_s must be finite times >= 0, "
                             f"got {rephase}")
        if config.dagger.reference_lead_from not in ("velocity_error", "goal_velocity"):
            raise ValueError("reference_lead_from must be 'velocity_error' or 'goal_velocity', got "
                             f"{config.dagger.reference_lead_from!r}")
        # the robots' velocities averaged over reference_velocity_smoothing_s (vx, vy in the heading frame, yaw
        # rate), restarted from the robot's own velocity when its episode starts
        self.robot_velocity = torch.zeros(self.env.num_envs, 3)
        self._fresh_velocity = torch.ones(self.env.num_envs, dtype=torch.bool)
        if (config.dagger.reference_kick_rate < 0 or min(config.dagger.reference_kick_size) < 0
                or config.dagger.reference_kick_duration_s < 0):
            raise ValueError("reference_kick_rate, reference_kick_size and reference_kick_duration_s must be "
                             "at least 0")
        # a spread-out kick's offset per control step, and the steps it has left, per world
        self._drift = torch.zeros(self.env.num_envs, 3)
        self._drift_steps = torch.zeros(self.env.num_envs, dtype=torch.long)
        if not (math.isfinite(config.dagger.action_noise) and config.dagger.action_noise >= 0):
            raise ValueError(f"action_noise must be a finite std >= 0, got {config.dagger.action_noise}")
        if config.dagger.robust_scale is not None and not config.dagger.robust_scale > 0:
            raise ValueError("robust_scale must be > 0 (or None for the plain squared error)")
        n_prior = int(round(config.dagger.prior_rollout_fraction * self.env.num_envs))
        self.prior_worlds = torch.arange(self.env.num_envs) < n_prior
        self.miner = HardNegativeMiner(config.mining, self.mined)
        # command mining (BFMTrainConfig.command_mining): the strided takes' rows of the library, and each one's
        # factor on its configured share
        self.configured_shares = self.pinned_shares.clone()
        strided = {c.name for c in strided_clips(config, self.mined)} if config.command_mining else set()
        self.command_mined = torch.tensor([i for i, name in enumerate(self.library.names) if name in strided],
                                          dtype=torch.long)
        self.command_weights = torch.ones(len(self.command_mined))
        self._sync_weights()
        self._eval_env: TrackingEnv | None = None
        self._falling_eval_env: TrackingEnv | None = None
        self.iteration = 0
        self.env_steps = 0
        self.wall_time = 0.0
        self.writer = SummaryWriter(str(self.log_dir / "tb"))

    # --- rollout and update -----------------------------------------------------------------------
    @torch.no_grad()
    def collect(self) -> dict[str, torch.Tensor]:
        env, model = self.env, self.model
        # The rollouts' prior and decoder with the normalisers folded in (the same actions to float rounding,
        # half the operations); the encoder runs only for the worlds that act on z ~ q (prior_worlds first).
        folded = FoldedBFM(model)
        sampled = slice(int(self.prior_worlds.sum()), None)
        keys = ("proprio", "goal", "mask", "privileged", "teacher", "velocity")
        store: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
        for _ in range(self.config.dagger.num_steps_per_env):
            if self.config.dagger.reference_kick_rate > 0:
                self._kick_references()
            if self.config.command_switch_rate > 0:
                self._switch_commands()
            if self.config.dagger.reference_rephase_s > 0:
                worlds = torch.nonzero(~env.interface.poses(self.masks)).squeeze(-1)
                env.rephase_reference(worlds, self.config.dagger.reference_rephase_s,
                                      self.config.dagger.reference_rephase_max_s)
            if self.config.dagger.place_reference:
                self._place_references()
            proprio, goal, privileged = env.real_proprio(), self._goals(), env.privileged_observation()
            with self.config.run.inference(), self._rollout_precision():
                teacher = self.proxy.act(privileged).float()
                shared = folded.shared(proprio)
                z, _ = folded.prior_from(shared, goal, self.masks)
                mu_q, sigma_q = model.encode_posterior(privileged[sampled], self.masks[sampled], z[sampled])
            teacher = env.target_to_action(env.action_to_target(teacher))
            velocity = planar_velocity(env.robot.root_quat, env.robot.root_lin_vel)  # the velocity head's label
            z = z.float()
            z[sampled] = mu_q.float() + sigma_q.float() * torch.randn(mu_q.shape, generator=self.generator)
            with self.config.run.inference(), self._rollout_precision():
                action = folded.decode_from(shared, z).float()
            for key, value in zip(keys, (proprio, goal, self.masks.clone(), privileged, teacher, velocity),
                                 strict=True):
                store[key].append(value)
            if self.config.dagger.action_noise > 0:  # explores states near the student's own (the labels stay)
                action = action + self.config.dagger.action_noise * torch.randn(action.shape, generator=self.generator)
            result = env.step_targets(env.action_to_target(action, ACTION_ANCHOR), action=action)
            if result.done.any():
                done = torch.nonzero(result.done).squeeze(-1)
                self._start_episodes(done)
        return {k: torch.cat(v) for k, v in store.items()}

    def _rollout_precision(self) -> torch.autocast:
        """bf16 autocast of the rollouts' network passes (DAggerConfig.rollout_precision), never of the env's."""
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=self._bf16_rollout)

    def _kick_references(self) -> None:
        """Move the clips of some worlds whose mask places the robot (DAggerConfig.reference_kick_rate,
        reference_kick_size): the teacher's label from there is a catch-up the goal shows. A kick spread over
        reference_kick_duration_s moves its clip by an equal part every control step until it is done."""
        env, cfg = self.env, self.config.dagger
        n = env.num_envs
        chance = torch.rand(n, generator=self.generator) < cfg.reference_kick_rate * env.dt
        worlds = torch.nonzero(chance & env.interface.places(self.masks)).squeeze(-1)
        if len(worlds):
            distance, yaw = cfg.reference_kick_size
            draw = torch.rand(len(worlds), 3, generator=self.generator)
            reach = distance * (1.0 + 2.0 * draw[:, 0]) / 3.0
            angle = 2.0 * torch.pi * draw[:, 1]
            offset = torch.stack((reach * torch.cos(angle), reach * torch.sin(angle),
                                  yaw * (2.0 * draw[:, 2] - 1.0)), -1)
            steps = max(1, round(cfg.reference_kick_duration_s / env.dt))
            self._drift[worlds], self._drift_steps[worlds] = offset / steps, steps
        drifting = torch.nonzero(self._drift_steps > 0).squeeze(-1)
        if len(drifting):
            env.shift_reference(drifting, self._drift[drifting])
            self._drift_steps[drifting] -= 1

    def _switch_commands(self) -> None:
        """Swap some command worlds' clips for other clips with steady commands, mid-episode
        (BFMTrainConfig.command_switch_rate): the robot as it is, told something else."""
        env = self.env
        chance = torch.rand(env.num_envs, generator=self.generator) < self.config.command_switch_rate * env.dt
        worlds = torch.nonzero(chance & self.command_worlds).squeeze(-1)
        if len(worlds) == 0:
            return
        choices = torch.nonzero(self.steady_clips & ~self.entries).squeeze(-1)
        weights = self.library.weights[choices].float()
        clips = choices[torch.multinomial(weights, len(worlds), replacement=True, generator=self.generator)]
        env.switch_clips(worlds, clips, self.library.sample_times(clips, self.generator, end_margin=1.0))

    def _place_references(self) -> None:
        """Keep the clips of the worlds whose mask says nothing of place near their place (DAggerConfig:
        reference_leash, reference_lead_s, reference_lead_from): ahead of the robot by the velocity their
        goal asks for less the robot's own (or by the goal's velocity)."""
        env, cfg = self.env, self.config.dagger
        worlds = torch.nonzero(~env.interface.places(self.masks)).squeeze(-1)
        lead = None
        if cfg.reference_lead_s > 0 and cfg.reference_lead_from == "velocity_error":
            self._smooth_robot_velocity()
        if cfg.reference_lead_s > 0 and len(worlds):
            velocity = env.reference_velocity(worlds)
            commanded = self.command_worlds[worlds]
            if commanded.any():
                velocity[commanded] = self.commands(worlds[commanded])
            if cfg.reference_lead_from == "velocity_error":
                velocity = velocity - self.robot_velocity[worlds]
            lead = velocity * torch.tensor([cfg.reference_lead_s, cfg.reference_lead_s, cfg.reference_yaw_lead_s])
            distance, yaw = cfg.reference_lead_max
            planar = lead[:, :2].norm(dim=-1, keepdim=True)
            lead[:, :2] *= (distance / planar.clamp_min(1e-9)).clamp(max=1.0)
            lead[:, 2] = lead[:, 2].clamp(-yaw, yaw)
        env.keep_reference_near_robot(worlds, *cfg.reference_leash, lead=lead)

    def _smooth_robot_velocity(self) -> None:
        """Step the average of every world's robot velocity (DAggerConfig.reference_velocity_smoothing_s)."""
        robot = self.env.robot
        now = torch.cat((planar_velocity(robot.root_quat, robot.root_lin_vel), robot.root_ang_vel[:, 2:3]), -1)
        tau = self.config.dagger.reference_velocity_smoothing_s
        rate = 1.0 if tau <= 0 else min(self.env.dt / tau, 1.0)
        self.robot_velocity += rate * (now - self.robot_velocity)
        self.robot_velocity[self._fresh_velocity] = now[self._fresh_velocity]
        self._fresh_velocity[:] = False

    def _goals(self) -> torch.Tensor:
        """The worlds' goals from their references; a command world's goal is its clip's command track at
        the reference's next time (``command_goal_prob``, ``bfm.goals.command_track``) as ``velocity_goal``
        sends it: the deployed goal exactly, its base height and level trunk too (the reference's height and
        tilt swing with the gait phase, a clock that no user's command carries). On an entry from standing
        the command rises from zero about half a window before the clip moves: a standing robot told to go.
        With ``CVAEConfig.goal_rate`` each goal has its rate beside it, a command's zero (it is steady)."""
        goal = self.env.control_goal(rate=self.config.cvae.goal_rate_kind)
        worlds = torch.nonzero(self.command_worlds).squeeze(-1)
        if len(worlds):
            commands = command_goals(self.commands(worlds), interface=self.env.interface)
            if self.config.cvae.goal_rate:
                commands = torch.cat((commands, torch.zeros_like(commands)), -1)
            goal[worlds] = commands
        return goal

    def commands(self, worlds: torch.Tensor) -> torch.Tensor:
        """(len(worlds), 3) these worlds' clips' command tracks at the reference's next frame."""
        lib, env = self.library, self.env
        clips = env.clip_ids[worlds]
        frame = torch.round((env.times[worlds] + env.dt) * lib.fps[clips]).long()
        frame = torch.minimum(frame.clamp(min=0), lib.num_frames[clips] - 1)
        return self.command_table[lib.start[clips] + frame]

    def _start_episodes(self, worlds: torch.Tensor) -> None:
        """New episodes in these worlds: their masks, then which of them are command worlds."""
        self.masks[worlds] = self._episode_masks(worlds)
        self.command_worlds[worlds] = self._command_flags(worlds)
        self._fresh_velocity[worlds] = True
        self._drift_steps[worlds] = 0  # a kick under way ends with its episode

    def _command_flags(self, worlds: torch.Tensor) -> torch.Tensor:
        """Which of these worlds, in the locomotion mode's mask on a clip with a steady command, are given
        that command."""
        locomotion = torch.as_tensor(mode_mask("locomotion", self.env.interface))
        chosen = torch.rand(len(worlds), generator=self.generator) < self.config.command_goal_prob
        return (self.masks[worlds] == locomotion).all(-1) & chosen & self.steady_clips[self.env.clip_ids[worlds]]

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        model = self.model
        mu_p, sigma_p, velocity = model.encode_prior_and_velocity(batch["proprio"], batch["goal"], batch["mask"])
        mu_q, sigma_q = model.encode_posterior(batch["privileged"], batch["mask"], mu_p)
        z = mu_q + sigma_q * torch.randn_like(mu_q)
        weight = self.config.dagger.prior_path_weight
        # both paths through the decoder in one pass: the same numbers as two calls of decode, in half the time
        latents = (z, mu_p) if weight > 0 else (z,)
        action, *deployed = model.decode_latents(batch["proprio"], latents)
        # the losses in fp32 even when the networks ran under bf16 autocast
        action, mu_q, sigma_q, mu_p, sigma_p = (t.float() for t in (action, mu_q, sigma_q, mu_p, sigma_p))
        error = (action - batch["teacher"]).pow(2).sum(-1)
        kl = gaussian_kl(mu_q, sigma_q, mu_p, sigma_p).mean()
        loss = self._robust(error).mean() + self.config.dagger.kl_weight_at(self.iteration) * kl
        parts = {"dagger": float(error.detach().mean()), "kl": float(kl.detach())}
        velocity_error = (velocity.float() - batch["velocity"]).pow(2).sum(-1).mean()
        parts["velocity"] = float(velocity_error.detach())
        loss = loss + self.config.dagger.velocity_weight * velocity_error
        if weight > 0:
            error_prior = (deployed[0].float() - batch["teacher"]).pow(2).sum(-1)
            loss = loss + weight * self._robust(error_prior).mean()
            parts["dagger_prior"] = float(error_prior.detach().mean())
        return loss, parts

    def _robust(self, error: torch.Tensor) -> torch.Tensor:
        """Per-sample loss of per-sample squared errors (DAggerConfig.robust_scale)."""
        c = self.config.dagger.robust_scale
        return error if c is None else 2.0 * c * (torch.sqrt(1.0 + error / c) - 1.0)

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        cfg = self.config.dagger
        self.model.update_normalizers(batch["proprio"], batch["goal"], batch["privileged"])
        n = batch["proprio"].shape[0]
        size = n // cfg.num_mini_batches
        totals: dict[str, float] = {}
        count = 0
        for _ in range(cfg.num_learning_epochs):
            order = torch.randperm(n, generator=self.generator)
            for k in range(cfg.num_mini_batches):
                idx = order[k * size:(k + 1) * size]
                minibatch = {key: value[idx] for key, value in batch.items()}
                if cfg.history_dropout > 0:
                    cuttable = (None if cfg.history_dropout_samples == "all"
                                else self.env.interface.places(minibatch["mask"]))
                    minibatch["proprio"] = self._cut_history(minibatch["proprio"], cfg.history_dropout, cuttable)
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self._bf16):
                    loss, parts = self.loss(minibatch)
                self.optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.max_grad_norm)
                self.optimizer.step()
                self._update_ema()
                for key, value in parts.items():
                    totals[key] = totals.get(key, 0.0) + value
                count += 1
        return {k: v / count for k, v in totals.items()}

    def _cut_history(self, proprio: torch.Tensor, share: float, cuttable: torch.Tensor | None = None) -> torch.Tensor:
        """``proprio`` (N, H * F) with a ``share`` of its rows (of the ``cuttable`` ones, (N,) bool, if given) cut
        to their last K frames (K uniform in 1..H-1), the older frames copies of the oldest kept
        (DAggerConfig.history_dropout)."""
        length = self.env.cfg.history_length
        n = proprio.shape[0]
        frames = proprio.reshape(n, length, -1)
        cut = torch.rand(n, generator=self.generator) < share
        if cuttable is not None:
            cut &= cuttable
        kept = torch.randint(1, length, (n,), generator=self.generator)
        first = torch.where(cut, length - kept, torch.zeros_like(kept))  # the oldest frame kept
        source = torch.maximum(torch.arange(length)[None], first[:, None])  # (N, H)
        return frames.gather(1, source[..., None].expand_as(frames)).reshape(n, -1)

    def _episode_masks(self, worlds: torch.Tensor) -> torch.Tensor:
        """New episodes' masks: the curriculum's; on an entry from standing or a turn on the spot, the locomotion
        mode's with ``standing_start_locomotion_prob`` or ``turning_locomotion_prob``; on a reach, the VR mode's
        with ``reaching_vr_prob`` (the BFM's Bernoulli masks only)."""
        masks = self.masks_curriculum.sample(len(worlds), self.env.interface, self.generator)
        if self.config.masks.strategy != "bernoulli":
            return masks  # a specialist's one mask, HOVER's two stages: the baselines' own strategies, unchanged
        clips = self.env.clip_ids[worlds]
        odds = torch.zeros(len(worlds))
        odds[self.entries[clips]] = self.config.standing_start_locomotion_prob
        odds[self.turns[clips]] = self.config.turning_locomotion_prob
        reach_odds = torch.where(self.reaches[clips], self.config.reaching_vr_prob, 0.0)
        draw = torch.rand(len(worlds), generator=self.generator)
        walk, reach = draw < odds, draw < reach_odds
        if walk.any():
            masks[walk] = torch.as_tensor(mode_mask("locomotion", self.env.interface))
        if reach.any():
            masks[reach] = torch.as_tensor(mode_mask("vr", self.env.interface))
        if self.config.styled_placed_only:
            unplaced = self.styled[clips] & ~self.env.interface.places(masks)
            masks[unplaced] = torch.as_tensor(mode_mask("tracking", self.env.interface))
        return masks

    @torch.no_grad()
    def _update_ema(self) -> None:
        if self.ema is None:
            return
        weight = 1.0 - self.config.dagger.ema_decay
        for averaged, trained in zip(self.ema.parameters(), self.model.parameters(), strict=True):
            averaged.lerp_(trained, weight)
        for averaged, trained in zip(self.ema.buffers(), self.model.buffers(), strict=True):
            averaged.copy_(trained)  # the normalisers are statistics, not weights: the latest ones

    @property
    def deployed_model(self) -> BFMCVAE:
        """The weights the BFM is evaluated and shipped with: the average when one is kept."""
        return self.ema if self.ema is not None else self.model

    def _sync_weights(self) -> None:
        """The env's sampling weights: the mined clips' own, and each added clip its share (the configured one;
        a command-mined take's scaled by its weight, the group's total kept)."""
        if self.library is self.mined:
            return
        mined = self.mined.weights
        k = self.mined.num_clips
        if len(self.command_mined):
            configured = self.configured_shares[self.command_mined - k]
            scaled = configured * self.command_weights
            self.pinned_shares[self.command_mined - k] = scaled * (configured.sum() / scaled.sum())
        self.library.weights[:k] = mined
        rest = 1.0 - float(self.pinned_shares.sum())
        self.library.weights[k:] = self.pinned_shares / rest * mined.sum()

    def train(self, iterations: int, progress: bool = True) -> None:
        cfg = self.config
        target = min(self.iteration + iterations, cfg.run.max_iterations)
        bar = tqdm(total=target - self.iteration, desc="BFM DAgger", disable=not progress, dynamic_ncols=True)
        while self.iteration < target and not cfg.run.out_of_time(self.wall_time):
            start = time.perf_counter()
            before = len(self.env.finished_episode_steps)
            self.model.eval()
            batch = self.collect()
            lengths = self.env.finished_episode_steps[before:]
            t_collect = time.perf_counter() - start
            self.model.train()
            torch.set_num_threads(cfg.run.update_threads)
            self.optimizer.param_groups[0]["lr"] = cfg.dagger.learning_rate_at(self.iteration)
            losses = self.update(batch)
            torch.set_num_threads(cfg.run.torch_threads)
            self.iteration += 1
            self.env_steps += batch["proprio"].shape[0]
            mean_len = float(np.mean(lengths)) if lengths else float("nan")
            if lengths:
                self.masks_curriculum.update(mean_len)
                self.env.update_curriculum()
            elapsed = time.perf_counter() - start
            self.wall_time += elapsed
            stats = {"iteration": self.iteration, "env_steps": self.env_steps, "wall_time": self.wall_time,
                     "episode_length": mean_len, "mask_p": self.masks_curriculum.p,
                     "fps": batch["proprio"].shape[0] / elapsed, "time_collect_share": t_collect / elapsed,
                     "kl_weight": cfg.dagger.kl_weight_at(self.iteration),
                     "learning_rate": self.optimizer.param_groups[0]["lr"],
                     **{f"loss/{k}": v for k, v in losses.items()}}
            for key, value in stats.items():
                if key != "iteration" and np.isfinite(value):
                    self.writer.add_scalar(key if "/" in key else f"train/{key}", value, self.iteration)
            with open(self.log_dir / "progress.jsonl", "a") as f:
                f.write(json.dumps(stats) + "\n")
            bar.update(1)
            bar.set_postfix(loss=f"{losses['dagger']:.3f}", kl=f"{losses['kl']:.2f}",
                            p=f"{self.masks_curriculum.p:.2f}", len=f"{mean_len:.0f}")
            self.end_iteration(cfg.mining, cfg.run.save_interval, target, last=cfg.run.out_of_time(self.wall_time))
        bar.close()

    def policy(self, mode="tracking") -> BFMPolicy:
        return BFMPolicy(self.deployed_model, self.config, mode_mask(mode))

    @property
    def eval_env(self) -> TrackingEnv:
        if self._eval_env is None:
            self._eval_env = make_eval_env(self.mined, self.env.cfg, randomize=True, seed=self.config.run.seed + 7)
        return self._eval_env

    @property
    def falling_eval_env(self) -> TrackingEnv:
        """The mining worlds for the masked modes: no distance termination, a world ends when it falls."""
        if self._falling_eval_env is None:
            self._falling_eval_env = make_eval_env(self.mined, self.env.cfg, randomize=True,
                                                   seed=self.config.run.seed + 7, success_distance=float("inf"))
        return self._falling_eval_env

    def masked_mining_mode(self) -> str | None:
        """The masked mode this mining evaluation also runs (config.mining_masked_modes in turn), or None."""
        modes = [m for m in self.config.mining_masked_modes if m]
        if self.config.masks.strategy == "fixed" or not modes:
            return None
        return modes[(self.iteration // max(self.config.mining.interval, 1)) % len(modes)]

    def mine(self) -> None:
        """Hard-negative mining as for the proxy, on the deployed BFM (prior mean, then decoder) in
        motion-tracking mode (a specialist: its mode), and in one masked mode judged by falling (a clip
        fails if it fails in either). The encoder's path is evaluated beside it on the same worlds and
        logged: the gap between the two is what the distillation still has to close."""
        masks = self.config.masks
        mode = masks.mode if masks.strategy == "fixed" else "tracking"
        seconds = self.config.mining.max_eval_seconds
        result = evaluate(self.policy(mode), self.eval_env, max_seconds=seconds)
        posterior = evaluate(self.policy(mode).with_latent("posterior"), self.eval_env, max_seconds=seconds)
        masked_mode = self.masked_mining_mode()
        masked = None
        if masked_mode is not None:
            masked = evaluate(self.policy(masked_mode), self.falling_eval_env, max_seconds=seconds, failure=fallen)
        commands = self._follow_commands()
        self.model.train()
        self.miner.update(result if masked is None else result.worst_of(masked), self.iteration)
        self._sync_weights()
        record = self.miner.history[-1]
        self.writer.add_scalar("mining/success_rate", record["success_rate"], self.iteration)
        self.writer.add_scalar("mining/mpkpe_mm", result.mean("mpkpe"), self.iteration)
        self.writer.add_scalar("mining/posterior_success_rate", posterior.success_rate, self.iteration)
        self.writer.add_scalar("mining/posterior_mpkpe_mm", posterior.mean("mpkpe"), self.iteration)
        extra = {}
        if masked is not None:
            self.writer.add_scalar(f"mining/{masked_mode}_no_fall", masked.success_rate, self.iteration)
            extra = {"masked_mode": masked_mode, "eval_masked": masked.to_dict()}
        commands_text = ""
        if commands is not None:
            per_command, overall, takes = commands
            if takes is not None:
                extra["command_mining"] = {"falls": takes,
                                           "weights": dict(zip(takes, self.command_weights.tolist(), strict=True))}
                failed = sum(falls > 0 for falls in takes.values())
                self.writer.add_scalar("mining/command_takes_failed", failed, self.iteration)
                commands_text = f"; strided takes fallen on: {failed} of {len(takes)}"
            self.writer.add_scalar("mining/commands_falls_per_min", overall.falls_per_minute, self.iteration)
            self.writer.add_scalar("mining/commands_speed_err", overall.speed_error, self.iteration)
            extra["commands"] = velocity_eval.to_dict(per_command, overall)
            commands_text = (f"; commands: {overall.falls_per_minute:.1f} falls/min, speed error "
                             f"{overall.speed_error:.3f} m/s" + commands_text)
        with open(self.log_dir / "mining.jsonl", "a") as f:
            f.write(json.dumps({**record, "eval": result.to_dict(), "eval_posterior": posterior.to_dict(),
                                **extra}) + "\n")
        masked_text = "" if masked is None else f"; {masked_mode}: no fall {masked.success_rate:.2f}"
        tqdm.write(f"[mining it {self.iteration}] prior: success {result.success_rate:.2f}, MPKPE "
                   f"{result.mean('mpkpe'):.1f} mm; posterior: success {posterior.success_rate:.2f}, "
                   f"MPKPE {posterior.mean('mpkpe'):.1f} mm{masked_text}{commands_text}")

    def _follow_commands(self) -> tuple[list, object, dict[str, int] | None] | None:
        """Every mining_commands_every-th mining evaluation: the deployed BFM on the studio's velocity
        commands from standing (one world each, randomisation off), and with command_mining on the strided
        takes' steady commands, whose falls then move those takes' weights; else None."""
        every = self.config.mining_commands_every
        if every <= 0 or (self.config.masks.strategy == "fixed" and self.config.masks.mode != "locomotion"):
            return None
        if (self.iteration // max(self.config.mining.interval, 1)) % every:
            return None
        lib, rows = self.library, self.command_mined
        middle = self.command_table[lib.start[rows] + lib.num_frames[rows] // 2]
        steady = {lib.names[int(r)]: tuple(float(v) for v in c) for r, c in zip(rows, middle, strict=True)}
        # the studio's commands and the takes' in one batch of worlds (clip names and command names differ)
        results, _ = velocity_eval.follow_commands(self.policy("locomotion"), self.env.cfg, worlds=1,
                                                   seconds=self.config.mining_commands_s,
                                                   commands={**velocity_eval.COMMANDS, **steady})
        per_command = [r for r in results if r.name in velocity_eval.COMMANDS]
        overall = velocity_eval.pooled("commands", per_command)
        if not steady:
            return per_command, overall, None
        takes = {r.name: r.falls for r in results if r.name in steady}
        mining = self.config.mining
        fell = torch.tensor([takes[name] > 0 for name in steady])
        self.command_weights = mined_weights(self.command_weights, fell, mining.up, mining.down,
                                             mining.min_weight, mining.max_weight)
        self._sync_weights()
        return per_command, overall, takes

    def _command_weights_state(self) -> dict:
        names = [self.library.names[int(i)] for i in self.command_mined]
        return {"clip_names": names, "weights": self.command_weights.tolist()}

    def _restore_command_weights(self, state: dict | None) -> None:
        """Command-mining weights saved by clip name (takes no longer mined are left out, new ones start at 1)."""
        if not state or not len(self.command_mined):
            return
        saved = dict(zip(state["clip_names"], state["weights"], strict=True))
        names = self._command_weights_state()["clip_names"]
        self.command_weights = torch.tensor([float(saved.get(name, 1.0)) for name in names])
        self._sync_weights()

    # --- checkpoints ------------------------------------------------------------------------------
    def save(self) -> Path:
        state = {
            "kind": CHECKPOINT_KIND + ".train", "format": 1, "config": to_dict(self.config),
            "dims": model_dims(self.model), "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
            **({"ema": self.ema.state_dict()} if self.ema is not None else {}),
            "iteration": self.iteration, "env_steps": self.env_steps, "wall_time": self.wall_time,
            "mask_p": self.masks_curriculum.p, "masks": self.masks, "miner": self.miner.state_dict(),
            "command_weights": self._command_weights_state(),
            "curriculum_scale": self.env.curriculum.scale, "proxy_checkpoint": self.proxy_checkpoint,
            "teacher": self.teacher,
            "torch_rng": torch.get_rng_state(), "generator": self.generator.get_state(),
        }
        return save_rotating(state, self.checkpoint_dir, self.iteration)

    def load(self, path: str | Path) -> None:
        state = torch.load(path, map_location="cpu", weights_only=False)
        if state.get("kind") != CHECKPOINT_KIND + ".train":
            raise ValueError(f"{path} is not a BFM training checkpoint")
        stored = state.get("teacher")
        if stored is not None and stored["fingerprint"] != self.teacher["fingerprint"]:
            raise ValueError(f"{path} was distilled from other teacher weights ({stored['path']}, fingerprint "
                             f"{stored['fingerprint']}) than {self.teacher['path']} has now "
                             f"({self.teacher['fingerprint']}); resume with the original teacher file "
                             "(--proxy FILE names a copy)")
        if not any(key.startswith("velocity_head.") for key in state["model"]):
            raise ValueError(f"{path} was saved before the BFM had its velocity head, and its optimiser state does "
                             "not fit; start a new run from its weights: --init-from on its exported file")
        optimizer = state["optimizer"]
        widened = self.model.goal_rate_in is not None and not any(k.startswith("goal_rate_") for k in state["model"])
        if widened:  # a run continued with the goal's rate (--take cvae.goal_rate): the branch starts at zero
            load_cvae_weights(self.model, state["model"])
            if self.ema is not None:
                load_cvae_weights(self.ema, state.get("ema") or state["model"])
            optimizer = _with_new_group(optimizer, self.optimizer.param_groups[-1])
        else:
            self.model.load_state_dict(state["model"])
            self._reset_ema(state.get("ema"))
        self.optimizer.load_state_dict(optimizer)
        self.iteration, self.env_steps, self.wall_time = state["iteration"], state["env_steps"], state["wall_time"]
        # Adam's state carries the rate it ran at; the config's schedule is the one to use (a --take of
        # dagger.learning_rate changes it mid-run, a plain resume keeps the stored value).
        self.optimizer.param_groups[0]["lr"] = self.config.dagger.learning_rate_at(self.iteration)
        self.optimizer.param_groups[1]["lr"] = self.config.dagger.velocity_learning_rate
        if len(self.optimizer.param_groups) > 2:
            self.optimizer.param_groups[2]["lr"] = self.config.dagger.goal_rate_learning_rate
        self.masks_curriculum.p = state["mask_p"]
        self.masks = state["masks"].clone()
        self.command_worlds = self._command_flags(torch.arange(self.env.num_envs))
        self._fresh_velocity[:] = True
        self.miner.load_state_dict(mined_clips_only(state["miner"], self.mined.names))
        self._sync_weights()
        self._restore_command_weights(state.get("command_weights"))
        self.env.curriculum.scale = state["curriculum_scale"]
        torch.set_rng_state(state["torch_rng"])
        self.generator.set_state(state["generator"])

    def init_from_policy(self, path: str | Path) -> str:
        """Start from a BFM policy file (a run whose folder is gone): its weights and normalisers, and from
        its card the mask-curriculum p and the counters when it records them; Adam starts fresh. The card's
        teacher fingerprint must be this teacher's: DAgger labels would otherwise come from other weights."""
        data = load_checkpoint(path, (CHECKPOINT_KIND, LEARNER_KIND), "BFM policy")
        card = data.get("card") or {}
        teacher = card.get("teacher")
        stored = teacher.get("fingerprint") if isinstance(teacher, dict) else None
        if stored != self.teacher["fingerprint"]:
            found = f"fingerprint {stored}" if stored else "no teacher fingerprint"
            raise ValueError(f"{path} records {found} in its card, but the teacher {self.teacher['path']} has "
                             f"fingerprint {self.teacher['fingerprint']}; start from a policy distilled from this "
                             "teacher (or name its teacher with --proxy)")
        load_cvae_weights(self.model, BFMPolicy.from_data(data).model.state_dict())  # linear skips it lacks start at 0
        self._reset_ema()
        restored = ["weights and normalisers"]
        if "mask_p" in card:
            self.masks_curriculum.p = float(card["mask_p"])
            self._start_episodes(torch.arange(self.env.num_envs))
            restored.append(f"mask p {self.masks_curriculum.p:.3f}")
        if "miner" in card:
            self.miner.restore_weights(mined_clips_only(card["miner"], self.mined.names))
            self._sync_weights()
            restored.append("mining weights")
        if card.get("command_weights") and len(self.command_mined):
            self._restore_command_weights(card["command_weights"])
            restored.append("command-mining weights")
        if "curriculum_scale" in card:
            self.env.curriculum.scale = float(card["curriculum_scale"])
            restored.append("curriculum scale")
        counters = [key for key in ("iteration", "env_steps", "wall_time") if key in card]
        for key in counters:
            setattr(self, key, type(getattr(self, key))(card[key]))
        if counters:
            restored.append(", ".join(counters))
        return "; ".join(restored)

    def _reset_ema(self, state: dict | None = None) -> None:
        """The average from a checkpoint, or restarted at the trained weights (a file that kept none)."""
        if self.ema is None:
            return
        self.ema.load_state_dict(state if state is not None else self.model.state_dict())


def _with_new_group(saved: dict, group: dict) -> dict:
    """A saved optimiser state with ``group`` (a live param group, its parameters the model's last) appended,
    fresh: Adam starts its moments for them at their first step."""
    used = sum(len(g["params"]) for g in saved["param_groups"])
    extra = {k: v for k, v in group.items() if k != "params"}
    extra["params"] = list(range(used, used + len(group["params"])))
    return {"state": saved["state"], "param_groups": [*saved["param_groups"], extra]}


def mined_clips_only(state: dict, names: list[str]) -> dict:
    """A miner's stored state less the clips that are no longer mined (a run whose mining once covered
    the standing clip): their weights are fixed shares now."""
    keep = [i for i, name in enumerate(state["clip_names"]) if name in names]
    if len(keep) == len(state["clip_names"]):
        return state
    index = torch.tensor(keep, dtype=torch.long)
    return {**state, "clip_names": [state["clip_names"][i] for i in keep], "weights": state["weights"][index],
            "consecutive_failures": state["consecutive_failures"][index]}
