"""The paper's tracking metrics (section V.A), accumulated per world over a rollout.

- MPJPE (rad): mean absolute joint-angle error over the 23 controlled joints.
- MPKPE (mm): mean per-keypoint position error over the tracked links, in the world frame.
- E_lin (m/s), E_ang (rad/s): norm of the root linear / angular velocity error (world frame).
- MPKPE_VR (mm): the same over the three VR bodies only (head and hands), three-point teleoperation's error.
- E_lin,xy (m/s), E_ang,z (rad/s): the locomotion metrics: planar root velocity error in the heading frame
  and yaw-rate error (``command_errors``: the same against a velocity command instead of a reference).
Each is averaged over the frames a world was alive (up to and including its termination).
"""

from __future__ import annotations

import dataclasses

import torch

from bfm.motion.library import ReferenceState
from bfm.robot import G1
from bfm.rotations import quat_rotate_inverse, yaw_quat
from bfm.sim.rewards import RobotState

# the VR bodies' places among the tracked links
VR_LINKS = [int(i) for i in G1.tracked_index(G1.vr_bodies)]
METRIC_NAMES = ("mpjpe", "mpkpe", "mpkpe_vr", "e_lin", "e_ang", "e_lin_xy", "e_ang_z")


def planar_velocity(root_quat: torch.Tensor, root_lin_vel: torch.Tensor) -> torch.Tensor:
    """(N, 2) root velocity in the heading frame (x forward, y left), as a locomotion command reads it."""
    return quat_rotate_inverse(yaw_quat(root_quat), root_lin_vel)[:, :2]


def link_errors(robot: RobotState, ref: ReferenceState) -> torch.Tensor:
    """(N, links) distance of each tracked link to the reference's, m; their mean is MPKPE."""
    return (robot.body_pos - ref.body_pos).norm(dim=-1)


def frame_errors(robot: RobotState, ref: ReferenceState) -> dict[str, torch.Tensor]:
    link_error = link_errors(robot, ref)
    vel_xy = planar_velocity(robot.root_quat, robot.root_lin_vel)
    ref_vel_xy = planar_velocity(ref.root_quat, ref.root_lin_vel)
    return {
        "mpjpe": (robot.joint_pos - ref.joint_pos).abs().mean(-1),
        "mpkpe": link_error.mean(-1) * 1000.0,
        "mpkpe_vr": link_error[:, VR_LINKS].mean(-1) * 1000.0,
        "e_lin": (robot.root_lin_vel - ref.root_lin_vel).norm(dim=-1),
        "e_ang": (robot.root_ang_vel - ref.root_ang_vel).norm(dim=-1),
        "e_lin_xy": (vel_xy - ref_vel_xy).norm(dim=-1),
        "e_ang_z": (robot.root_ang_vel[:, 2] - ref.root_ang_vel[:, 2]).abs(),
    }


def command_errors(robot: RobotState, command: torch.Tensor) -> dict[str, torch.Tensor]:
    """Errors to velocity commands (N, 3: vx, vy in the heading frame, yaw rate): |v_xy - command| (m/s)
    and |yaw rate - command| (rad/s)."""
    return {"speed": (planar_velocity(robot.root_quat, robot.root_lin_vel) - command[:, :2]).norm(dim=-1),
            "yaw_rate": (robot.root_ang_vel[:, 2] - command[:, 2]).abs()}


@dataclasses.dataclass
class MetricAccumulator:
    num_envs: int

    def __post_init__(self) -> None:
        self.sums = {name: torch.zeros(self.num_envs, dtype=torch.float64) for name in METRIC_NAMES}
        self.frames = torch.zeros(self.num_envs, dtype=torch.float64)

    def add(self, errors: dict[str, torch.Tensor], alive: torch.Tensor) -> None:
        weight = alive.to(torch.float64)
        for name in METRIC_NAMES:
            self.sums[name] += torch.nan_to_num(errors[name].to(torch.float64), nan=0.0) * weight
        self.frames += weight

    def means(self) -> dict[str, torch.Tensor]:
        frames = self.frames.clamp_min(1.0)
        return {name: self.sums[name] / frames for name in METRIC_NAMES}
