"""Clips that start from standing still: a moving clip entered from the G1's default pose.

The fetched clips are loops that start mid-gait, so a policy trained on them by reference state
initialisation never sees a robot at rest start to walk; a velocity command given to a standing robot
then has nothing in the data to follow. ``standing_start`` builds that entry: the default pose held, then
a smooth blend into the clip as it plays (joints and height interpolated, the heading and tilt slerped,
the root carried by the blended velocity), then the clip itself from where the blend leaves it.
"""

from __future__ import annotations

import numpy as np
import torch

from bfm.motion.clip import MotionClip
from bfm.robot import G1, STAND_ROOT_HEIGHT
from bfm.rotations import quat_slerp, yaw_quat

ENTRY_SUFFIX = "@from_standing"  # appended to the name of a clip entered from standing
ENTRY_HOLD_S = 0.5  # how long an entry stands still before its blend into the clip begins
HOLD_MARK = "@h"  # an entry held longer than ENTRY_HOLD_S: <clip>@h<hold seconds>@from_standing


def entry_hold(name: str) -> float:
    """How long the entry ``name`` stands still before its blend (ENTRY_HOLD_S unless its name says)."""
    head = name.removesuffix(ENTRY_SUFFIX)
    return float(head.rsplit(HOLD_MARK, 1)[1]) if HOLD_MARK in head else ENTRY_HOLD_S


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def mean_speed(clip: MotionClip) -> float:
    """Mean planar speed of the clip's root (m/s)."""
    return float(np.linalg.norm(clip.root_lin_vel[:, :2], axis=1).mean())


def standing_start(clip: MotionClip, hold_s: float = ENTRY_HOLD_S, blend_s: float = 1.0,
                   after_s: float = 2.5) -> MotionClip:
    """``clip`` entered from standing: ``hold_s`` in the default pose facing the clip's first heading,
    ``blend_s`` of blending into the clip from its first frame, then ``after_s`` more of the clip. Named
    ``<clip>@from_standing``."""
    if hold_s < 0 or blend_s <= 0 or after_s < 0:
        raise ValueError("hold_s and after_s must be >= 0 and blend_s > 0")
    fps = clip.fps
    hold, blend = int(round(hold_s * fps)), int(round(blend_s * fps))
    played = min(blend + int(round(after_s * fps)) + 1, clip.num_frames)
    if played <= blend:
        raise ValueError(f"clip '{clip.name}' ({clip.duration:.2f} s) is shorter than the blend ({blend_s} s)")
    frames = hold + played
    # alpha: 0 while holding, rising smoothly to 1 over the blend, 1 after; tau: the clip's frame played
    alpha = _smoothstep((np.arange(frames) - hold) / blend)
    tau = np.clip(np.arange(frames) - hold, 0, played - 1)
    a = alpha[:, None]

    default = np.zeros(clip.joint_pos.shape[1])
    default[G1.controlled_in_29] = G1.default_joint_pos
    joint_pos = (1.0 - a) * default + a * clip.joint_pos[tau]

    first = torch.as_tensor(clip.root_quat[:1], dtype=torch.float64)
    upright = yaw_quat(first).expand(frames, -1)
    root_quat = quat_slerp(upright, torch.as_tensor(clip.root_quat[tau], dtype=torch.float64),
                           torch.as_tensor(a, dtype=torch.float64)).numpy()

    # the root moves by the clip's own velocity scaled by alpha, so it never jumps; once alpha is 1 it
    # follows the clip's path shifted by where the blend left it
    velocity = clip.root_lin_vel[tau, :2] * a
    velocity[tau == 0] = 0.0
    xy = clip.root_pos[0, :2] + np.cumsum(np.concatenate([np.zeros((1, 2)), velocity[1:] / fps]), axis=0)
    height = (1.0 - alpha) * STAND_ROOT_HEIGHT + alpha * clip.root_pos[tau, 2]
    root_pos = np.concatenate([xy, height[:, None]], axis=1)
    held = "" if abs(hold_s - ENTRY_HOLD_S) < 1e-9 else f"{HOLD_MARK}{hold_s:g}"
    return MotionClip(name=clip.name + held + ENTRY_SUFFIX, fps=fps, root_pos=root_pos, root_quat=root_quat,
                      joint_pos=joint_pos, source=f"{clip.source} [entered from standing]")
