"""How the studio's controls become an action: mode presets, goal overrides, and the latent math.

- Modes are the named element masks of ``bfm.foundation.modes`` (``MODES``); any other mask is "custom".
- The goal is the reference's full goal (``ControlInterface.goal_from_reference``) with two live
  overrides from ``bfm.goals``: VR targets (world positions of head and hands) replace those keypoints,
  and a velocity command replaces the locomotion elements (planar velocity, yaw rate, height, level trunk).
- With a latent model (the BFM), z comes from the prior through ``bfm.foundation.latent.LatentRule``:
  composition ``z = (1 - α) μ(s, g⊙m_A) + α μ(s, g⊙m_B)`` (paper V.C, interpolation),
  modulation ``z = (1 + λ) z_0 - λ μ(s, ∅)`` (classifier-free-guidance-like extrapolation), where z_0 is
  μ(s, g⊙m) or the composition; then the decoder gives the action.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from bfm.foundation.latent import LatentRule
from bfm.foundation.modes import MODES as MODE_PATTERNS
from bfm.foundation.modes import mode_mask, mode_of
from bfm.goals import velocity_goal, vr_goal
from bfm.interface import INTERFACE, seen_velocity
from bfm.metrics import MetricAccumulator, command_errors, frame_errors, link_errors
from bfm.robot import G1
from bfm.rotations import projected_gravity
from bfm.sim.env import TrackingEnv
from studio.policy import LoadedPolicy

MODES: dict[str, np.ndarray] = {name: mode_mask(name) for name in MODE_PATTERNS}
VR_TARGETS = ("head", "left_hand", "right_hand")
# The G1's head is part of its torso link, whose origin sits at the waist: the head target a person drags
# is this far above the torso keypoint the model tracks (heading frame; the head mesh's centre).
HEAD_OFFSET = np.array([0.0, 0.0, 0.39])


@dataclasses.dataclass
class Controls:
    """Everything a person steers; one copy lives in the session, rollouts take a snapshot."""

    mask: np.ndarray = dataclasses.field(default_factory=lambda: MODES["tracking"].copy())
    vr_enabled: bool = False
    vr_targets: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((3, 3)))  # world, VR_TARGETS
    velocity_enabled: bool = False
    velocity: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))  # vx, vy, yaw rate
    blend_enabled: bool = False
    blend_a: str = "root_only"
    blend_b: str = "keypoints_only"
    alpha: float = 0.5
    lam: float = 0.0

    @property
    def mode(self) -> str:
        return mode_of(self.mask)

    def copy(self) -> Controls:
        return dataclasses.replace(self, mask=self.mask.copy(), vr_targets=self.vr_targets.copy(),
                                   velocity=self.velocity.copy())


_VEL = [INTERFACE.element(n).start for n in ("root.lin_vel.x", "root.lin_vel.y", "root.ang_vel.z")]
_VR_DIMS = INTERFACE.expand(torch.as_tensor(MODES["vr"]))
_LOCOMOTION_DIMS = INTERFACE.expand(torch.as_tensor(MODES["locomotion"]))


def build_goal(env: TrackingEnv, controls: Controls, overrides: bool = True, rate: str | None = None) -> torch.Tensor:
    """The full goal (N, goal_dim) for the env's next reference, with the live overrides applied: VR targets
    (``bfm.goals.vr_goal``) and the velocity command (``bfm.goals.velocity_goal``) replace their elements.
    When the overrides supply every element in use, the reference's goal is not computed (zeros instead):
    driving and VR have no clip to read, and the loop's budget is tight. With ``rate`` (a model that reads the
    goal's rate: "reference" or "observed", ``TrackingEnv.control_goal``), (N, 2 * goal_dim): the clip's rate
    beside it; on the overridden elements a steady command's (zero) and targets held where they are (zero, or
    as the moving robot sees them move, "observed")."""
    g = INTERFACE.goal_dim
    if not overrides:
        return env.control_goal(rate=rate)
    goal = (env.control_goal(rate=rate) if uses_clip(controls)
            else torch.zeros(env.num_envs, g if rate is None else 2 * g))
    robot = env.robot
    if controls.vr_enabled:
        vr, _ = vr_goal(robot.root_pos, robot.root_quat, *tracked_vr_points(controls.vr_targets, robot.root_quat[0]))
        goal[:, :g][:, _VR_DIMS] = vr[:, _VR_DIMS]
        if rate is not None:
            goal[:, g:][:, _VR_DIMS] = 0.0 if rate == "reference" else _still_targets_rate(controls, robot)
    if controls.velocity_enabled:
        vel, _ = velocity_goal(goal.shape[0], *map(float, controls.velocity))
        goal[:, :g][:, _LOCOMOTION_DIMS] = vel[:, _LOCOMOTION_DIMS]
        if rate is not None:
            goal[:, g:][:, _LOCOMOTION_DIMS] = 0.0
    return goal


def _still_targets_rate(controls: Controls, robot) -> torch.Tensor:
    """(N, 9) the VR targets, held where they are in the world, as the moving robot sees them move."""
    points = torch.as_tensor(tracked_vr_points(controls.vr_targets, robot.root_quat[0]), dtype=torch.float32)
    points = points[None].expand(robot.root_pos.shape[0], -1, -1)
    return seen_velocity(points, torch.zeros_like(points), robot).reshape(points.shape[0], -1)


def heading_rotation(root_quat) -> np.ndarray:
    w, x, y, z = (float(v) for v in root_quat)
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tracked_vr_points(targets: np.ndarray, root_quat) -> np.ndarray:
    """VR targets as people place them (head, hands) -> the bodies the model tracks (torso, wrists)."""
    out = np.array(targets, dtype=np.float64)
    out[0] -= heading_rotation(root_quat) @ HEAD_OFFSET
    return out


def vr_targets_on_robot(body_pos: np.ndarray, root_quat) -> np.ndarray:
    """Targets where the robot's head and hands are now (the inverse of ``tracked_vr_points``)."""
    out = np.array(body_pos, dtype=np.float64)
    out[0] += heading_rotation(root_quat) @ HEAD_OFFSET
    return out


def carry_vr_targets(targets: np.ndarray, old_root: np.ndarray, new_root: np.ndarray) -> np.ndarray:
    """Targets moved with the robot from one root pose (x, y, z, qw, qx, qy, qz) to another: the same
    place relative to its feet and heading (a reset must not leave them where the robot was)."""
    r_old, r_new = heading_rotation(old_root[3:7]), heading_rotation(new_root[3:7])
    local = (np.asarray(targets) - [old_root[0], old_root[1], 0.0]) @ r_old  # rows: R_old^T (t - p)
    return local @ r_new.T + [new_root[0], new_root[1], 0.0]


def uses_clip(controls: Controls) -> bool:
    """Does the goal a latent model sees take anything from the reference clip? Not when every element in
    use (the mask, or both composed modes) comes from a live override: VR targets, the velocity command."""
    supplied = np.zeros(INTERFACE.num_elements, dtype=bool)
    if controls.vr_enabled:
        supplied |= MODES["vr"]
    if controls.velocity_enabled:
        supplied |= MODES["locomotion"]
    masks = [mode_mask(controls.blend_a), mode_mask(controls.blend_b)] if controls.blend_enabled else [controls.mask]
    return any(bool((m & ~supplied).any()) for m in masks)


def mode_label(controls: Controls) -> str:
    """What the session is doing, in a few words: the mode, or the composition while composing."""
    if controls.blend_enabled:
        return f"compose {controls.blend_a} → {controls.blend_b} (α {controls.alpha:.2f})"
    return controls.mode


def standing_height(model) -> float:
    """Root height at which the standing pose's feet just touch the floor."""
    import mujoco

    data = mujoco.MjData(model)
    probe = 0.6  # low enough that the feet are in the floor, so contacts report how deep
    data.qpos[:3], data.qpos[3:7], data.qpos[7:] = (0.0, 0.0, probe), (1.0, 0.0, 0.0, 0.0), G1.default_joint_pos
    mujoco.mj_forward(model, data)
    depth = min((data.contact[i].dist for i in range(data.ncon)), default=0.0)
    return probe - depth + 1e-3


def standing_qpos(root: np.ndarray, height: float) -> np.ndarray:
    """The standing pose at a root's place and heading (x, y from ``root``, yaw of its quaternion)."""
    w, x, y, z = root[3:7]
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.concatenate(([root[0], root[1], height, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)],
                           G1.default_joint_pos))


@dataclasses.dataclass
class Decision:
    targets: torch.Tensor  # (N, 23) absolute joint targets
    goal: torch.Tensor  # (N, goal_dim) the goal the controls asked for
    z: torch.Tensor | None  # (N, latent) when a latent model decided


def latent_rule(controls: Controls) -> LatentRule:
    """The session's mask, or its composition of two modes, with its λ (``bfm.foundation.latent``)."""
    if controls.blend_enabled:
        return LatentRule(torch.as_tensor(mode_mask(controls.blend_a)),
                          torch.as_tensor(mode_mask(controls.blend_b)), controls.alpha, controls.lam)
    return LatentRule(torch.as_tensor(controls.mask), None, 0.0, controls.lam)


def latent(model, proprio: torch.Tensor, goal: torch.Tensor, controls: Controls) -> torch.Tensor:
    return latent_rule(controls).latent(model, proprio, goal)


def action_to_targets(env: TrackingEnv, model, action: torch.Tensor) -> torch.Tensor:
    """A latent model's action in its own action space (``action_anchor``, default the env's)."""
    return env.action_to_target(action, getattr(model, "action_anchor", None), getattr(model, "action_scale", None))


@torch.no_grad()
def decide(env: TrackingEnv, policy: LoadedPolicy, controls: Controls, overrides: bool = True,
           previous: tuple[Controls, float] | None = None) -> Decision:
    """The action for the env's next step. ``previous`` (controls, w): a blend-in from other controls,
    z = (1 - w) z(previous) + w z(controls), for a latent model."""
    rate = getattr(policy.model, "goal_rate_kind", None) if policy.is_latent else None
    goal = build_goal(env, controls, overrides, rate)
    if policy.is_latent:
        proprio = env.real_proprio()
        z = latent(policy.model, proprio, goal, controls)
        if previous is not None and previous[1] < 1.0:
            before, w = previous
            z = (1.0 - w) * latent(policy.model, proprio, build_goal(env, before, overrides, rate), before) + w * z
        targets = action_to_targets(env, policy.model, policy.model.decode(proprio, z))
        return Decision(targets, goal[:, :INTERFACE.goal_dim], z)
    return Decision(policy.model(env), goal, None)


# --- safety and live metrics -------------------------------------------------------------------------
FALL_HEIGHT = 0.35  # m: the pelvis this low means the robot is down (standing height 0.78)
FALL_TILT = -0.3  # projected gravity z above this: torso tilted more than about 72 degrees


def fallen(env: TrackingEnv) -> torch.Tensor:
    robot = env.robot
    gravity_z = projected_gravity(robot.root_quat)[:, 2]
    finite = torch.isfinite(robot.root_pos).all(-1) & torch.isfinite(robot.joint_pos).all(-1)
    return ~finite | (robot.root_pos[:, 2] < FALL_HEIGHT) | (gravity_z > FALL_TILT)


_VR_BODIES = G1.tracked_index(G1.vr_bodies)


def live_metrics(env: TrackingEnv, result, goal: torch.Tensor, controls: Controls,
                 on_clip: bool = True) -> dict[str, float]:
    """Keypoint error to the reference (NaN with no clip underneath), velocity error to the goal in
    effect, VR error when on (env 0)."""
    robot = result.robot
    to_command = command_errors(robot, goal[:, _VEL])
    out = {
        # MPKPE alone: the loop's budget has no room for the other frame errors
        "keypoint_error_mm": float(link_errors(robot, result.ref)[0].mean() * 1000.0) if on_clip else float("nan"),
        "velocity_error_mps": float(to_command["speed"][0]),
        "yaw_rate_error": float(to_command["yaw_rate"][0]),
    }
    if controls.vr_enabled:
        tracked = tracked_vr_points(controls.vr_targets, robot.root_quat[0])
        targets = torch.as_tensor(tracked, dtype=robot.body_pos.dtype)
        out["vr_error_mm"] = float((robot.body_pos[0, _VR_BODIES] - targets).norm(dim=-1).mean() * 1000.0)
    return out


# --- headless rollouts ------------------------------------------------------------------------------
_ROLLOUT_METRICS = {"mpkpe_mm": "mpkpe", "mpjpe_rad": "mpjpe", "e_lin_xy": "e_lin_xy", "e_ang_z": "e_ang_z"}


@torch.no_grad()
def rollout(library, policy: LoadedPolicy, controls: Controls, clip_ids: list[int], seconds: float,
            start_times: list[float] | None = None) -> list[dict]:
    """Each clip in its own world from ``start_times`` for ``seconds`` under ``controls`` (goals from the
    reference, no live overrides); per clip: the paper's tracking metrics and how often the robot fell."""
    from bfm.sim.env import EnvConfig
    from bfm.sim.randomization import RandomizationConfig

    n = len(clip_ids)
    cfg = EnvConfig(num_envs=n, randomization=RandomizationConfig(enabled=False), nthread=1, max_episode_s=1e9)
    env = TrackingEnv(cfg, library)
    ids = torch.as_tensor(clip_ids)
    env.reset_to(torch.arange(n), ids, torch.as_tensor(start_times or [0.0] * n, dtype=torch.float32))
    acc = MetricAccumulator(n)
    falls = torch.zeros(n, dtype=torch.long)
    steps = int(round(seconds / env.dt))
    try:
        for _ in range(steps):
            decision = decide(env, policy, controls, overrides=False)
            result = env.step_targets(decision.targets, auto_reset=False)
            acc.add(frame_errors(result.robot, result.ref), torch.ones(n, dtype=torch.bool))
            down = fallen(env) | result.unstable
            falls += down.long()
            if down.any():
                idx = torch.nonzero(down).squeeze(-1)
                env.reset_to(idx, env.clip_ids[idx], env.times[idx])
    finally:
        env.close()
    means = acc.means()
    return [{"clip": library.names[int(c)], "steps": steps, "falls": int(falls[k]),
             **{key: round(float(means[metric][k]), 5) for key, metric in _ROLLOUT_METRICS.items()}}
            for k, c in enumerate(clip_ids)]
