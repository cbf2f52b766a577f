"""Goal builders for each source of control (paper V.B). Each fills only its part of the control
interface and returns the goal with its matching element mask.

- ``tracking_goal``: a clip at a time (every element).
- ``vr_goal``: three world-frame targets (head, left hand, right hand) as a user drags them: expressed
  relative to the robot's current root in its heading frame, which stands in for the reference root a
  teleoperator does not provide (OmniH2O does the same).
- ``velocity_goal``: a command (vx, vy, yaw rate) in the heading frame, plus the base height and a level
  trunk that a locomotion command implies; ``command_track`` the command a clip implies at each frame.
"""

from __future__ import annotations

import torch

from bfm.foundation.modes import mode_mask
from bfm.interface import INTERFACE, ControlInterface
from bfm.motion.library import ReferenceState
from bfm.robot import G1, STAND_ROOT_HEIGHT, short_body_name
from bfm.rotations import quat_rotate_inverse, yaw_quat

# the goal's velocity-command elements (of INTERFACE), in command_track's order (vx, vy, yaw rate)
COMMAND_ELEMENTS = torch.tensor([INTERFACE.element(name).start
                                 for name in ("root.lin_vel.x", "root.lin_vel.y", "root.ang_vel.z")])


def _as_batch(x, n: int, dim: int) -> torch.Tensor:
    t = torch.as_tensor(x, dtype=torch.float32)
    if t.shape == (dim,):
        t = t.expand(n, dim)
    if t.shape != (n, dim):
        raise ValueError(f"expected shape ({dim},) or ({n}, {dim}), got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError("goal values must be finite")
    return t


def tracking_goal(ref: ReferenceState, robot_root_pos: torch.Tensor, robot_root_quat: torch.Tensor,
                  interface: ControlInterface = INTERFACE) -> tuple[torch.Tensor, torch.Tensor]:
    goal = interface.goal_from_reference(ref, robot_root_pos, robot_root_quat)
    mask = torch.as_tensor(mode_mask("tracking", interface)).expand(goal.shape[0], -1)
    return goal, mask


def vr_goal(robot_root_pos: torch.Tensor, robot_root_quat: torch.Tensor, head_pos_w, left_hand_pos_w,
            right_hand_pos_w, interface: ControlInterface = INTERFACE) -> tuple[torch.Tensor, torch.Tensor]:
    """Three-point teleoperation goal from world-frame targets of the VR bodies (G1.vr_bodies order)."""
    n = robot_root_pos.shape[0]
    goal = torch.zeros(n, interface.goal_dim)
    heading = yaw_quat(robot_root_quat)
    for body, target in zip(G1.vr_bodies, (head_pos_w, left_hand_pos_w, right_hand_pos_w), strict=True):
        target = _as_batch(target, n, 3)
        local = quat_rotate_inverse(heading, target - robot_root_pos)
        goal[:, interface.element(f"keypoints.{short_body_name(body)}").slice] = local
    mask = torch.as_tensor(mode_mask("vr", interface)).expand(n, -1)
    return goal, mask


def command_track(clip, window_s: float = 1.0) -> torch.Tensor:
    """(frames, 3) the velocity command a clip implies at each frame, as ``velocity_goal`` takes it: its
    root's (vx, vy) in the heading frame and its yaw rate, each averaged over ``window_s`` centred on the
    frame (shorter at the clip's ends). The average removes the swing within each stride, and keeps what
    the take does over seconds: the fetched loops start from rest, speed up and stop again (the forward
    walk's mean speed is 0.63 m/s, 0.86 m/s in its middle), so one command per clip would say 0.63 to a
    walk at 0.86 and to its stop."""
    quat = torch.as_tensor(clip.root_quat, dtype=torch.float32)
    planar = quat_rotate_inverse(yaw_quat(quat), torch.as_tensor(clip.root_lin_vel, dtype=torch.float32))[:, :2]
    yaw_rate = torch.as_tensor(clip.root_ang_vel[:, 2], dtype=torch.float32)[:, None]
    values = torch.cat((planar, yaw_rate), -1)  # (T, 3)
    half = max(int(round(window_s * clip.fps / 2)), 0)
    sums = torch.cat((torch.zeros(1, 3), values.cumsum(0)))
    frames = torch.arange(len(values))
    lo, hi = (frames - half).clamp(min=0), (frames + half + 1).clamp(max=len(values))
    return (sums[hi] - sums[lo]) / (hi - lo)[:, None].float()


def velocity_goal(n: int, vx: float, vy: float, yaw_rate: float, base_height: float = STAND_ROOT_HEIGHT,
                  interface: ControlInterface = INTERFACE) -> tuple[torch.Tensor, torch.Tensor]:
    """Locomotion command for n worlds (heading frame: x forward, y left; yaw rate in rad/s)."""
    values = torch.tensor([vx, vy, yaw_rate, base_height], dtype=torch.float32)
    if not torch.isfinite(values).all():
        raise ValueError("velocity command must be finite")
    goal = command_goals(values[:3].expand(n, 3), base_height, interface)
    mask = torch.as_tensor(mode_mask("locomotion", interface)).expand(n, -1)
    return goal, mask


def command_goals(commands: torch.Tensor, base_height: float = STAND_ROOT_HEIGHT,
                  interface: ControlInterface = INTERFACE) -> torch.Tensor:
    """Goals (N, goal_dim) of per-world commands (N, 3: vx, vy, yaw rate): each command's velocity
    elements, the base height and a level trunk (roll and pitch targets zero); the rest zero."""
    goal = torch.zeros(commands.shape[0], interface.goal_dim)
    elements = [interface.element(name).start for name in ("root.lin_vel.x", "root.lin_vel.y", "root.ang_vel.z")]
    goal[:, elements] = commands.to(goal.dtype)
    goal[:, interface.element("root.pos.z").start] = base_height
    return goal
