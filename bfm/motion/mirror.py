"""Left-right mirroring of G1 clips (reflection through the robot's sagittal x-z plane).

The G1 is built symmetric: left and right joints share their axes, so a reflection swaps each left
joint with its right twin, negates the roll and yaw joints (axes x and z flip under y -> -y; pitch,
knee and elbow axes are y and keep their sign), negates y of positions and linear velocities, and
maps a rotation R to M R M with M = diag(1, -1, 1), i.e. quaternion (w, x, y, z) -> (w, -x, y, -z);
angular velocities, being axial vectors, become (-wx, wy, -wz). ``tests/test_clip.py`` checks this
against forward kinematics: the mirrored clip's bodies are the reflected bodies of the original.

Used to augment a training set (``MotionLibrary.with_mirrors``): a clip the policy tracks in one
direction gives it the other, e.g. sideways walking to the right for sideways walking to the left.
"""

from __future__ import annotations

import numpy as np

from bfm.motion.clip import MotionClip
from bfm.robot import JOINT_NAMES_29

MIRROR_SUFFIX = "__mirror"


def mirror_side(name: str) -> str:
    """A joint's or body's twin on the other side: ``left_knee_joint`` <-> ``right_knee_joint``."""
    return name.replace("left_", "@").replace("right_", "left_").replace("@", "right_")


def _joint_mirror() -> tuple[np.ndarray, np.ndarray]:
    """Index of each joint's twin and the sign its value takes under the reflection (29-joint order)."""
    index, sign = [], []
    for name in JOINT_NAMES_29:
        index.append(JOINT_NAMES_29.index(mirror_side(name)))
        sign.append(-1.0 if ("_roll_" in name or "_yaw_" in name) else 1.0)
    return np.array(index), np.array(sign)


JOINT_MIRROR_INDEX, JOINT_MIRROR_SIGN = _joint_mirror()
_Y_FLIP = np.array([1.0, -1.0, 1.0])
_AXIAL_FLIP = np.array([-1.0, 1.0, -1.0])
_QUAT_FLIP = np.array([1.0, -1.0, 1.0, -1.0])


def mirror_name(name: str) -> str:
    """``walk`` -> ``walk__mirror`` and back."""
    return name[: -len(MIRROR_SUFFIX)] if name.endswith(MIRROR_SUFFIX) else name + MIRROR_SUFFIX


def mirror_clip(clip: MotionClip) -> MotionClip:
    """The clip reflected left-right (mirroring twice gives the clip back)."""
    joints = lambda q: q[:, JOINT_MIRROR_INDEX] * JOINT_MIRROR_SIGN  # noqa: E731
    return MotionClip(
        name=mirror_name(clip.name), fps=clip.fps,
        root_pos=clip.root_pos * _Y_FLIP, root_quat=clip.root_quat * _QUAT_FLIP,
        joint_pos=joints(clip.joint_pos), joint_vel=joints(clip.joint_vel),
        root_lin_vel=clip.root_lin_vel * _Y_FLIP, root_ang_vel=clip.root_ang_vel * _AXIAL_FLIP,
        source=f"mirror of {clip.source or clip.name}",
    )
