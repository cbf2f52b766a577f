"""Observation terms as pure tensor functions (paper sections III.C and IV.B).

- Privileged proprioception s^{p,sim} = [p, q, theta, p_dot, q_dot, omega, a_{t-1}]: tracked-body positions,
  joint positions, body orientations, body linear velocities, joint velocities, body angular velocities
  and the previous action, bodies expressed in the robot's heading frame around its root.
- Privileged goal s^{g,sim} = [p_hat - p, q_hat - q, theta_hat (-) theta, v_hat - v, omega_hat - omega,
  p_hat - p_root, theta_hat (-) theta_root] for the next reference frame, rotated into the robot's heading
  frame. Rotations are 6D (tangent / normal) features of the relative rotation.
- Real proprioception s^{p,real} frame = [q, q_dot, omega_root, g, a_{t-1}], stacked over 25 steps by the
  environment: only what the G1's encoders and IMU measure.
"""

from __future__ import annotations

import torch

from bfm.motion.library import ReferenceState
from bfm.rotations import projected_gravity, quat_conj, quat_mul, quat_rotate_inverse, quat_to_matrix, yaw_matrix
from bfm.sim.rewards import RobotState


def _matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a (N, M, 3) times b (N, 3, K), per world. Eager, one bmm (4x faster than N*M tiny matmuls, measured);
    under torch.compile, the 3-term products as elementwise work that inductor fuses with its neighbours
    (0.30 ms instead of 0.98 ms for the privileged observation's products at N=256, measured; eager, the
    elementwise form is 4x slower than the bmm)."""
    if torch.compiler.is_compiling():
        return (a[..., :, None] * b[:, None]).sum(-2)
    return torch.bmm(a, b)


def _left(m: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """m (N, 3, 3) times every r (N, B, 3, k)."""
    n, b, _, k = r.shape
    if torch.compiler.is_compiling():
        return (m[:, None, :, :, None] * r[:, :, None, :, :]).sum(-2)
    out = torch.bmm(m, r.permute(0, 2, 1, 3).reshape(n, 3, b * k))
    return out.reshape(n, 3, b, k).permute(0, 2, 1, 3)


def _right(r: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Every r (N, B, 3, 3) times m (N, 3, k)."""
    n, b = r.shape[:2]
    return _matmul(r.reshape(n, b * 3, 3), m).reshape(n, b, 3, m.shape[-1])


def _tan_norm_columns(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 2) x and z columns -> the 6D rotation feature."""
    return torch.cat((m[..., :, 0], m[..., :, 1]), dim=-1)


def privileged_proprio(robot: RobotState, last_action: torch.Tensor, default_joint_pos: torch.Tensor) -> torch.Tensor:
    n, nb = robot.root_pos.shape[0], robot.body_pos.shape[1]
    heading = yaw_matrix(robot.root_quat)  # (N, 3, 3)
    # Row vectors times R rotate world vectors into the heading frame (v_local = R^T v); one batched
    # product for positions and both velocities.
    vectors = torch.cat((robot.body_pos[:, 1:] - robot.root_pos[:, None], robot.body_lin_vel, robot.body_ang_vel), 1)
    local = _matmul(vectors, heading)
    xz = quat_to_matrix(robot.body_quat)[..., ::2]  # only the x and z axes are needed
    local_rot = _tan_norm_columns(_left(heading.transpose(1, 2), xz))
    return torch.cat(
        (
            robot.root_pos[:, 2:3],
            local[:, : nb - 1].reshape(n, -1),
            local_rot.reshape(n, -1),
            local[:, nb - 1: 2 * nb - 1].reshape(n, -1),
            local[:, 2 * nb - 1:].reshape(n, -1),
            robot.joint_pos - default_joint_pos,
            robot.joint_vel * 0.1,
            last_action,
        ),
        dim=-1,
    )


def privileged_goal(robot: RobotState, ref: ReferenceState) -> torch.Tensor:
    n, nb = robot.root_pos.shape[0], robot.body_pos.shape[1]
    heading = yaw_matrix(robot.root_quat)
    heading_t = heading.transpose(1, 2)
    vectors = torch.cat(
        (ref.body_pos - robot.body_pos, ref.body_lin_vel - robot.body_lin_vel,
         (ref.body_ang_vel - robot.body_ang_vel) * 0.1, ref.body_pos - robot.root_pos[:, None]), 1)
    local = _matmul(vectors, heading).reshape(n, 4, nb * 3)
    ref_rot = quat_to_matrix(ref.body_quat)
    # target (-) current in the heading frame: R_h^T R_target R_current^T R_h; its x and z columns.
    to_body = quat_to_matrix(quat_mul(ref.body_quat, quat_conj(robot.body_quat)))
    to_root = _right(ref_rot, quat_to_matrix(robot.root_quat).transpose(-1, -2))
    both = torch.cat((to_body, to_root), 1)
    rel = _tan_norm_columns(_left(heading_t, _right(both, heading[..., ::2]))).reshape(n, 2, nb * 6)
    return torch.cat(
        (local[:, 0], ref.joint_pos - robot.joint_pos, rel[:, 0], local[:, 1], local[:, 2], local[:, 3], rel[:, 1]),
        dim=-1,
    )


def real_proprio_frame(robot: RobotState, last_action: torch.Tensor, default_joint_pos: torch.Tensor) -> torch.Tensor:
    ang_vel_body = quat_rotate_inverse(robot.root_quat, robot.root_ang_vel)
    return torch.cat(
        (
            robot.joint_pos - default_joint_pos,
            robot.joint_vel * 0.1,
            ang_vel_body * 0.25,
            projected_gravity(robot.root_quat),
            last_action,
        ),
        dim=-1,
    )


def privileged_proprio_dim(num_bodies: int, num_joints: int) -> int:
    return 1 + (num_bodies - 1) * 3 + num_bodies * 12 + 3 * num_joints


def privileged_goal_dim(num_bodies: int, num_joints: int) -> int:
    return num_bodies * 24 + num_joints


def real_proprio_frame_dim(num_joints: int) -> int:
    return 3 * num_joints + 6
