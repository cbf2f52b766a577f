"""Typed configuration of proxy-agent training."""

from __future__ import annotations

import dataclasses

from bfm.configs import RunConfig
from bfm.sim.env import EnvConfig


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """rsl-rl PPO settings; defaults follow BeyondMimic / mjlab's G1 tracking configuration."""

    num_steps_per_env: int = 24
    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    # Starts low: with a 1104-dim privileged input, Adam's first steps move the mean action so far that
    # 1e-3 gave a KL of ~9 in the first update (measured); the adaptive schedule raises it when KL allows.
    # With 256 worlds it never does: from iteration-6175 weights one full update (same weights, same
    # rollout) moves KL(old || new) by 0.013 at rsl-rl's 1e-5 floor, 0.11 at 1e-4 and 80-200 at 1e-3
    # (measured), so the rate sits at the floor with KL inside the [0.005, 0.02] band. With 1024 and 4096
    # worlds per update it moved between 1e-5 and 7.6e-5.
    learning_rate: float = 3.0e-5
    schedule: str = "adaptive"  # adaptive to the KL target, as in rsl-rl
    desired_kl: float = 0.01
    clip_param: float = 0.2
    gamma: float = 0.99
    lam: float = 0.95
    entropy_coef: float = 0.005
    value_loss_coef: float = 1.0
    max_grad_norm: float = 1.0
    # 0.5 x action_scale 0.25 = 0.125 rad of exploration on top of the reference; 1.0 shook the robot so
    # hard that episodes stayed at ~0.5 s for the first 0.5M steps (measured).
    init_noise_std: float = 0.5
    actor_hidden_dims: tuple[int, ...] = (512, 256, 128)  # MLP widths of the policy network
    critic_hidden_dims: tuple[int, ...] = (512, 256, 128)  # MLP widths of the value network
    activation: str = "elu"  # hidden-layer activation, by its rsl-rl name
    obs_normalization: bool = True  # running mean / std normalisation of the actor's and critic's inputs
    # bf16 autocast in the PPO update (rsl-rl's ``use_mixed_precision``). On this machine's AMX/AVX512-bf16
    # CPU a minibatch of the 1104-dim actor + critic takes 23 ms instead of 65-75 ms (measured); the update
    # was 60% of an iteration. "auto" turns it on only where oneDNN reports bf16 support.
    mixed_precision: str = "auto"  # "auto" | "on" | "off"


def mixed_precision_enabled(setting: str) -> bool:
    if setting not in ("auto", "on", "off"):
        raise ValueError(f"mixed_precision must be auto, on or off, got {setting!r}")
    if setting == "auto":
        import torch

        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return setting == "on"


# Fields of PPOConfig that shape the networks: a checkpoint resumes under any other change.
NETWORK_FIELDS = ("actor_hidden_dims", "critic_hidden_dims", "activation", "obs_normalization")


@dataclasses.dataclass(frozen=True)
class MiningConfig:
    """Hard-negative mining over clips (paper III.C): periodic evaluation of every training clip."""

    enabled: bool = True
    interval: int = 50  # iterations between evaluations
    up: float = 1.5  # weight factor for a clip the policy failed
    down: float = 0.8  # weight factor for a clip it tracked to the end
    min_weight: float = 0.1
    max_weight: float = 20.0
    max_eval_seconds: float = 30.0  # long clips are judged on their first part
    # Randomised worlds per clip in each evaluation. With one, a clip's verdict is one draw of pushes and
    # dynamics: checkpoints of iterations 17850-19150 kept for scoring 10 of 13 acceptance clips tracked
    # 7.2-8.25 on 52 worlds. With more, a clip's weight moves by its success share s (x up^(1-s) down^s), it counts
    # as failed when s < 0.5, and checkpoints are kept by the mean acceptance clips tracked. Cost, 14
    # training clips with the 30 s cap beside two training runs: 9.9 s for 1, 13.3 s for 2, 17.3 s for 4
    # worlds per clip (measured), against ~180 s of training between evaluations.
    eval_repeats: int = 1
    plateau_patience: int = 5  # evaluations without a better success rate before filtering
    plateau_tolerance: float = 0.01
    # Consecutive failed evaluations that mark a clip implausible: 20 x 50 iterations. With 5 the main run
    # filtered walk_sideway_right at iteration 8250 while it was tracked in 36-50% of evaluations and
    # still improving (119 -> 504 steps survived); the clips that never learn fail far longer streaks
    # (61-140 evaluations there).
    filter_after_failures: int = 20
    # ...unless it is still being learnt: a clip whose mean tracked share (steps followed before failing,
    # over its length) rose by more than this from the first to the second half of those evaluations is
    # kept. Before iteration 10200 walk_backward failed 20 evaluations in a row while surviving 160-390 of 520 steps
    # and rising (mean 0.47 -> 0.62); "consistently fails" (paper III.C) should not cover that. None: off.
    filter_progress_margin: float | None = 0.05
    # Filtering judges clips "beyond the capabilities of the current proxy"; that only means something once
    # the proxy tracks most of the set. Without these guards a policy still learning plateaued at 7%
    # success and 13 of 14 clips were filtered (seen).
    filter_min_success: float = 0.6
    max_filter_fraction: float = 0.25  # of the enabled clips, per filtering event
    # Clips an earlier run filtered (its record: the policy file's card), kept out of training from the start
    # of this one; still evaluated, recorded in filtered_clips.json with iteration -1. A new run from a
    # policy file otherwise re-admits every clip.
    carried_filters: tuple[str, ...] = ()

    def __post_init__(self):
        if self.eval_repeats < 1:
            raise ValueError(f"mining.eval_repeats must be at least 1, got {self.eval_repeats}")


@dataclasses.dataclass(frozen=True)
class ProxyTrainConfig:
    env: EnvConfig = EnvConfig(num_envs=256)
    ppo: PPOConfig = PPOConfig()
    mining: MiningConfig = MiningConfig()
    split: str = "train"
    # Training clips that are also trained left-right mirrored (bfm/motion/mirror.py), ("all",) for every
    # one. The mirror of a clip tracked in one direction is a second clip of the other (sideways right ->
    # left, a clockwise arc -> anticlockwise); the iteration-8950 policy tracked 0.29 of the mirrored train
    # clips against 0.64 of the originals (DR off), so it has not learnt the symmetry by itself.
    mirror_clips: tuple[str, ...] = ()
    # While collecting, torch_threads 2 rather than the usual 1: the physics threads and torch never run at
    # once (the env step is synchronous), so torch may have both cores between physics calls; 2 instead of 1
    # took policy inference and the per-step bookkeeping from 0.24 to 0.16 s per iteration, 3.9k -> 4.2k
    # steps/s alone on this machine (measured). Two runs sharing the cores want 1 each.
    run: RunConfig = RunConfig(torch_threads=2)
    # Checkpoints kept under checkpoints/best/ by how many acceptance clips (locomotion + turning of
    # motions/splits.json) the mining evaluation tracked to their end; 0: none. The rotating checkpoints keep
    # only the last three, and the score moves by several clips between neighbouring evaluations (one
    # randomised world per clip), so the good ones were lost; re-evaluate these with more worlds before shipping.
    keep_best: int = 4
    curriculum_interval: int = 1  # iterations between penalty-curriculum updates
    normalizer_warmup_steps: int = 48  # zero-action steps that seed the observation normaliser
    # With --init-from and no saved critic: PPO iterations in which the actor is frozen and only the fresh
    # critic learns (at critic_warmup_learning_rate), so the warm actor is not moved by the advantages of an
    # untrained value function. The adaptive schedule would otherwise see KL 0 and leave the rate alone.
    critic_warmup_iterations: int = 50
    critic_warmup_learning_rate: float = 1.0e-3  # rsl-rl's default rate, for the critic alone
