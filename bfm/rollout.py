"""A rollout runner: drive the simulator with the BFM under any latent rule (a mode, a blend of two modes,
modulation) and any goal source (a clip's reference or a stream of commands), recording states, actions,
latents and the paper's per-frame errors."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch

from bfm.foundation.cvae import BFMCVAE
from bfm.foundation.latent import LatentRule, latent_action
from bfm.foundation.policy import ACTION_ANCHOR
from bfm.goals import velocity_goal
from bfm.metrics import METRIC_NAMES, frame_errors
from bfm.sim.env import TrackingEnv

GoalSource = Callable[[TrackingEnv, int], torch.Tensor]


def clip_goal(env: TrackingEnv, step: int, rate: str | None = None) -> torch.Tensor:
    """The clip's reference as a full goal (with its rate of the given kind, ``TrackingEnv.control_goal``); the
    rule's mask picks what the BFM sees."""
    return env.control_goal(rate=rate)


def command_goal(commands: torch.Tensor) -> GoalSource:
    """A stream of (vx, vy, yaw_rate) commands, one row per control step (the last row repeats)."""
    commands = torch.as_tensor(commands, dtype=torch.float32).reshape(-1, 3)

    def source(env: TrackingEnv, step: int) -> torch.Tensor:
        vx, vy, yaw = commands[min(step, len(commands) - 1)].tolist()
        return velocity_goal(env.num_envs, vx, vy, yaw)[0]

    return source


@dataclasses.dataclass
class RolloutRecord:
    root_pos: torch.Tensor  # (T, N, 3)
    root_lin_vel: torch.Tensor  # (T, N, 3)
    root_ang_vel: torch.Tensor  # (T, N, 3)
    joint_pos: torch.Tensor  # (T, N, 23)
    actions: torch.Tensor  # (T, N, 23), normalised targets
    latents: torch.Tensor  # (T, N, latent)
    errors: dict[str, torch.Tensor]  # (T, N) each, against the clip reference
    terminated: torch.Tensor  # (T, N)

    @property
    def alive(self) -> torch.Tensor:
        """(T, N): frames up to and including each world's first termination."""
        dead_before = torch.cumsum(self.terminated.int(), 0) - self.terminated.int()
        return dead_before == 0

    def summary(self) -> dict[str, float]:
        alive = self.alive.float()
        out = {name: float((self.errors[name] * alive).sum() / alive.sum().clamp_min(1)) for name in METRIC_NAMES}
        out["survival"] = float(alive.mean())
        return out


@torch.no_grad()
def run_rollout(model: BFMCVAE, env: TrackingEnv, rule: LatentRule, steps: int,
                goal_source: GoalSource | None = None,
                residual: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None) -> RolloutRecord:
    """Step ``env`` (already reset where wanted) for ``steps`` control steps without resets. The goals come
    from ``goal_source``, by default the clip's (``clip_goal``, with the rate the model reads)."""
    frames: dict[str, list[torch.Tensor]] = {k: [] for k in ("root_pos", "root_lin_vel", "root_ang_vel",
                                                            "joint_pos", "actions", "latents", "terminated")}
    errors: dict[str, list[torch.Tensor]] = {name: [] for name in METRIC_NAMES}
    for step in range(steps):
        proprio = env.real_proprio()
        goal = clip_goal(env, step, model.config.goal_rate_kind) if goal_source is None else goal_source(env, step)
        action, z = latent_action(model, rule, proprio, goal)
        if residual is not None:
            action = action + residual(proprio, z)
        targets = env.action_to_target(action, ACTION_ANCHOR)
        result = env.step_targets(targets, action=action, auto_reset=False)
        robot = result.robot
        for key, value in (("root_pos", robot.root_pos), ("root_lin_vel", robot.root_lin_vel),
                           ("root_ang_vel", robot.root_ang_vel), ("joint_pos", robot.joint_pos),
                           ("actions", action), ("latents", z), ("terminated", result.terminated)):
            frames[key].append(value.clone())
        for name, value in frame_errors(robot, result.ref).items():
            errors[name].append(value)
    stacked = {k: torch.stack(v) for k, v in frames.items()}
    return RolloutRecord(errors={k: torch.stack(v) for k, v in errors.items()}, **stacked)
