"""The reward of the paper's Table I: task terms, penalties and regularisation, with a curriculum factor.

Each term is a pure function of a ``RewardInputs`` batch returning one value per world; the configured
weight multiplies it. Task terms are exp(-error / sigma) kernels in [0, 1] (the paper gives weights only;
the kernel widths are our choice, in the range of PHC / BeyondMimic); penalty and regularisation terms are
non-negative costs whose weights (negative) come from Table I, scaled by the curriculum factor.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch

from bfm.motion.library import ReferenceState
from bfm.rotations import projected_gravity, quat_diff_angle, quat_to_rpy, wrap_angle


@dataclasses.dataclass
class RobotState:
    """Batched robot state in the world frame (quaternions wxyz), tracked bodies in G1 order."""

    root_pos: torch.Tensor
    root_quat: torch.Tensor
    root_lin_vel: torch.Tensor
    root_ang_vel: torch.Tensor  # world frame
    joint_pos: torch.Tensor
    joint_vel: torch.Tensor
    body_pos: torch.Tensor
    body_quat: torch.Tensor
    body_lin_vel: torch.Tensor
    body_ang_vel: torch.Tensor
    foot_force: torch.Tensor  # (N, 2) normal force on each sole
    joint_torque: torch.Tensor  # (N, 23) actuator torque, mean over the control step


@dataclasses.dataclass
class RewardInputs:
    robot: RobotState
    ref: ReferenceState
    action: torch.Tensor
    last_action: torch.Tensor
    terminated: torch.Tensor  # bool (N,)
    foot_contact: torch.Tensor  # bool (N, 2)
    first_contact: torch.Tensor  # bool (N, 2): touched down this step
    air_time: torch.Tensor  # (N, 2) seconds in the air before this touch-down
    # Static robot data, as tensors.
    joint_lower: torch.Tensor
    joint_upper: torch.Tensor
    torque_limit: torch.Tensor
    velocity_limit: torch.Tensor
    feet: torch.Tensor  # tracked-body indices of the feet
    selected: torch.Tensor  # tracked-body indices of the selected keypoints
    hip_joints: torch.Tensor  # joint indices


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    # Task (Table I)
    body_pos: float = 1.0
    body_pos_selected: float = 1.6
    body_pos_feet: float = 2.1
    body_rot: float = 0.5
    body_vel: float = 0.5
    body_ang_vel: float = 0.5
    dof_pos: float = 0.75
    dof_vel: float = 0.5
    # Penalty (Table I)
    torque_limits: float = -5.0
    dof_pos_limits: float = -10.0
    dof_vel_limits: float = -5.0
    termination: float = -200.0
    # Regularisation (Table I)
    torque: float = -0.000001
    action_rate: float = -0.5
    feet_orientation: float = -2.0
    feet_heading_alignment: float = -0.02
    feet_air_time: float = -10.0
    slippage: float = -1.0
    hip_pos: float = -1.0
    close_feet_distance: float = -0.5
    # Kernel widths of the task terms (mean squared error units).
    sigma_body_pos: float = 0.01  # m^2
    # Width of the selected-keypoint term alone; None: sigma_body_pos. A wider one (BeyondMimic's anchor
    # term has a 0.3 m std, i.e. ~0.1 m^2) keeps a gradient toward the reference's path out to ~0.5 m after
    # a push, where the 0.01 m^2 kernels give none beyond 0.2 m, while the body and feet terms keep their
    # precision.
    sigma_body_pos_selected: float | None = None
    sigma_body_rot: float = 0.1  # rad^2
    sigma_body_vel: float = 1.0  # (m/s)^2
    sigma_body_ang_vel: float = 10.0  # (rad/s)^2
    sigma_dof_pos: float = 0.1  # rad^2
    sigma_dof_vel: float = 10.0  # (rad/s)^2
    # Thresholds of penalty and regularisation terms.
    soft_limit: float = 0.95  # fraction of the joint, torque and velocity ranges before a penalty starts
    air_time_threshold: float = 0.25  # s: a touch-down after a shorter swing costs (shuffling)
    min_feet_distance: float = 0.12  # m, in the ground plane
    contact_force: float = 1.0  # N: a sole with more normal force is in contact

    def __post_init__(self):
        # A kernel exp(-err / sigma) with sigma <= 0 gives inf or NaN rewards many steps later, in PPO's loss.
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name.startswith("sigma_") and value is not None and not value > 0:
                raise ValueError(f"reward kernel width {field.name} must be positive, got {value}")


@dataclasses.dataclass(frozen=True)
class CurriculumConfig:
    """Scale of penalty and regularisation terms: starts small, grows while episodes are long (ASAP-style)."""

    initial: float = 0.1
    minimum: float = 0.1
    maximum: float = 1.0
    rate: float = 0.02  # multiplicative change per update
    grow_above_steps: float = 150.0  # mean episode length (control steps) above which it grows
    shrink_below_steps: float = 50.0


@dataclasses.dataclass(frozen=True)
class TerminationCurriculumConfig:
    """Tracking tolerance that starts loose and tightens as episodes get long (ASAP's termination
    curriculum): a fresh policy is not cut off by drift before it has learnt to stay up."""

    enabled: bool = True
    initial: float = 0.6  # m, mean link distance
    rate: float = 0.01  # multiplicative change per update
    tighten_above_steps: float = 100.0  # mean episode length above which it tightens
    loosen_below_steps: float = 30.0


class TerminationCurriculum:
    def __init__(self, config: TerminationCurriculumConfig, final: float):
        self.config = config
        self.final = final
        self.distance = max(config.initial, final) if config.enabled else final

    def update(self, mean_episode_steps: float) -> float:
        c = self.config
        if not c.enabled:
            return self.distance
        if mean_episode_steps > c.tighten_above_steps:
            self.distance *= 1.0 - c.rate
        elif mean_episode_steps < c.loosen_below_steps:
            self.distance *= 1.0 + c.rate
        self.distance = float(min(max(self.distance, self.final), max(c.initial, self.final)))
        return self.distance


class PenaltyCurriculum:
    def __init__(self, config: CurriculumConfig = CurriculumConfig()):
        self.config = config
        self.scale = config.initial

    def update(self, mean_episode_steps: float) -> float:
        c = self.config
        if mean_episode_steps > c.grow_above_steps:
            self.scale *= 1.0 + c.rate
        elif mean_episode_steps < c.shrink_below_steps:
            self.scale *= 1.0 - c.rate
        self.scale = float(min(max(self.scale, c.minimum), c.maximum))
        return self.scale


def _kernel(mse: torch.Tensor, sigma: float) -> torch.Tensor:
    return torch.exp(-mse / sigma)


def _body_sq(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return ((x - y) ** 2).sum(-1)  # (N, B)


# --- task terms ---------------------------------------------------------------------------------------
def body_pos(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    return _kernel(_body_sq(inp.robot.body_pos, inp.ref.body_pos).mean(-1), cfg.sigma_body_pos)


def body_pos_selected(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    sq = _body_sq(inp.robot.body_pos[:, inp.selected], inp.ref.body_pos[:, inp.selected])
    sigma = cfg.sigma_body_pos if cfg.sigma_body_pos_selected is None else cfg.sigma_body_pos_selected
    return _kernel(sq.mean(-1), sigma)


def body_pos_feet(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    sq = _body_sq(inp.robot.body_pos[:, inp.feet], inp.ref.body_pos[:, inp.feet])
    return _kernel(sq.mean(-1), cfg.sigma_body_pos)


def body_rot(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    angle = quat_diff_angle(inp.robot.body_quat, inp.ref.body_quat)
    return _kernel((angle ** 2).mean(-1), cfg.sigma_body_rot)


def body_vel(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    return _kernel(_body_sq(inp.robot.body_lin_vel, inp.ref.body_lin_vel).mean(-1), cfg.sigma_body_vel)


def body_ang_vel(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    return _kernel(_body_sq(inp.robot.body_ang_vel, inp.ref.body_ang_vel).mean(-1), cfg.sigma_body_ang_vel)


def dof_pos(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    return _kernel(((inp.robot.joint_pos - inp.ref.joint_pos) ** 2).mean(-1), cfg.sigma_dof_pos)


def dof_vel(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    return _kernel(((inp.robot.joint_vel - inp.ref.joint_vel) ** 2).mean(-1), cfg.sigma_dof_vel)


# --- penalties ----------------------------------------------------------------------------------------
def torque_limits(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    over = inp.robot.joint_torque.abs() - cfg.soft_limit * inp.torque_limit
    return (over.clamp_min(0.0) / inp.torque_limit).sum(-1)


def dof_pos_limits(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    mid = 0.5 * (inp.joint_lower + inp.joint_upper)
    half = 0.5 * (inp.joint_upper - inp.joint_lower) * cfg.soft_limit
    q = inp.robot.joint_pos
    return ((mid - half - q).clamp_min(0.0) + (q - mid - half).clamp_min(0.0)).sum(-1)


def dof_vel_limits(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    over = inp.robot.joint_vel.abs() - cfg.soft_limit * inp.velocity_limit
    return over.clamp(0.0, 1.0).sum(-1)


def termination(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    return inp.terminated.to(inp.action.dtype)


# --- regularisation -----------------------------------------------------------------------------------
def torque(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    return (inp.robot.joint_torque ** 2).sum(-1)


def action_rate(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    return ((inp.action - inp.last_action) ** 2).sum(-1)


def feet_orientation(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    """Tilt of a sole in contact: the gravity direction's horizontal part in the foot frame."""
    g = projected_gravity(inp.robot.body_quat[:, inp.feet])  # (N, 2, 3)
    return (g[..., :2].norm(dim=-1) * inp.foot_contact).sum(-1)


def feet_heading_alignment(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    """Feet yaw against the pelvis yaw (both feet), in radians."""
    foot_yaw = quat_to_rpy(inp.robot.body_quat[:, inp.feet])[..., 2]
    root_yaw = quat_to_rpy(inp.robot.root_quat)[:, 2:3]
    return wrap_angle(foot_yaw - root_yaw).abs().sum(-1)


def feet_air_time(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    """Touch-downs after swings shorter than the threshold (cost in seconds short of it)."""
    short = (cfg.air_time_threshold - inp.air_time).clamp_min(0.0)
    return (short * inp.first_contact).sum(-1)


def slippage(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    speed_sq = (inp.robot.body_lin_vel[:, inp.feet, :2] ** 2).sum(-1)
    return (speed_sq * inp.foot_contact).sum(-1)


def hip_pos(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    return (inp.robot.joint_pos[:, inp.hip_joints] ** 2).sum(-1)


def close_feet_distance(inp: RewardInputs, cfg: RewardConfig) -> torch.Tensor:
    feet = inp.robot.body_pos[:, inp.feet, :2]
    distance = (feet[:, 0] - feet[:, 1]).norm(dim=-1)
    return (distance < cfg.min_feet_distance).to(distance.dtype)


TASK_TERMS: dict[str, Callable] = {
    "body_pos": body_pos, "body_pos_selected": body_pos_selected, "body_pos_feet": body_pos_feet,
    "body_rot": body_rot, "body_vel": body_vel, "body_ang_vel": body_ang_vel,
    "dof_pos": dof_pos, "dof_vel": dof_vel,
}
PENALTY_TERMS: dict[str, Callable] = {
    "torque_limits": torque_limits, "dof_pos_limits": dof_pos_limits,
    "dof_vel_limits": dof_vel_limits, "termination": termination,
}
REGULARIZATION_TERMS: dict[str, Callable] = {
    "torque": torque, "action_rate": action_rate, "feet_orientation": feet_orientation,
    "feet_heading_alignment": feet_heading_alignment, "feet_air_time": feet_air_time,
    "slippage": slippage, "hip_pos": hip_pos, "close_feet_distance": close_feet_distance,
}


def max_task_reward(cfg: RewardConfig) -> float:
    return sum(getattr(cfg, name) for name in TASK_TERMS)


def compute_reward(inp: RewardInputs, cfg: RewardConfig, curriculum_scale: float
                   ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Total reward (N,) and each weighted term (for logging)."""
    terms: dict[str, torch.Tensor] = {}
    for name, fn in TASK_TERMS.items():
        terms[name] = getattr(cfg, name) * fn(inp, cfg)
    for name, fn in {**PENALTY_TERMS, **REGULARIZATION_TERMS}.items():
        weight = getattr(cfg, name)
        if weight != 0.0:
            terms[name] = curriculum_scale * weight * fn(inp, cfg)
    total = torch.stack(list(terms.values())).sum(0)
    return total, terms
