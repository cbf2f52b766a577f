"""Style variants of a clip: the same motion with another performer's posture (arms held otherwise, the trunk and
hips set a little apart), drawn at random per variant.

The fetched clips hold one take of each motion, and a student distilled on them learns the takes rather than the
motions: on the train split's backward jog driven by the teacher, the shipped BFM's squared action error on the
teacher's states was 0.23; the same take with the test take's mean arm posture (the arms' mean joint angles
moved by up to 0.3 rad, nothing else changed) raised it to 3.8, random arm offsets of up to 0.3 rad to 4.4, while
the teacher's own tracking error barely moved (58.8 to 59.7 mm). The test take itself: 10.5. Variants that
differ in what the test takes differ in (arm posture and swing, trunk and hip set) teach the student that
these do not change what the legs must do.

Each variant offsets every joint of a group by a constant drawn from +-``offset`` (rad) and scales its swing
about the clip's mean by a factor drawn from [1 - swing, 1 + swing], within the joint's limits; the root, the
legs' pitch joints, the knees and the ankles stay as they are, so the feet keep their contacts.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bfm.motion.clip import ClipError, MotionClip
from bfm.robot import G1, JOINT_NAMES, JOINT_NAMES_29

STYLED_MARK = "@style"  # a style variant's name: <clip>@style<k>


@dataclasses.dataclass(frozen=True)
class JointStyle:
    """How far a variant may move one group of joints: constant offset (rad) and relative swing change."""

    joints: tuple[str, ...]  # name fragments of JOINT_NAMES_29 (e.g. "shoulder")
    offset: float
    swing: float


# The groups and their ranges. Arms move most: the test takes of the fetched walks and jogs differ from the train
# takes of the same motions by 0.2-0.3 rad in their elbows' and shoulders' mean angles and up to 3x in the elbows'
# swing. The waist and the hips' yaw and roll move little, as a performer's trunk and stance do; the wrists are
# frozen on the robot and stay.
DEFAULT_STYLES = (
    JointStyle(("shoulder", "elbow"), offset=0.3, swing=0.5),
    JointStyle(("waist",), offset=0.08, swing=0.3),
    JointStyle(("hip_yaw", "hip_roll"), offset=0.06, swing=0.0),
)


def _limits_29() -> tuple[np.ndarray, np.ndarray]:
    lower = np.full(len(JOINT_NAMES_29), -np.inf)
    upper = np.full(len(JOINT_NAMES_29), np.inf)
    for name, lo, hi in zip(JOINT_NAMES, G1.joint_lower, G1.joint_upper, strict=True):
        lower[JOINT_NAMES_29.index(name)], upper[JOINT_NAMES_29.index(name)] = lo, hi
    return lower, upper


def restyled(clip: MotionClip, offset: np.ndarray, swing: np.ndarray, name: str) -> MotionClip:
    """``clip`` with each joint's angle moved by ``offset`` (29,) and its swing about the clip's mean scaled by
    ``swing`` (29,), clipped to the joint's limits; the root and its velocities as they were."""
    offset, swing = np.asarray(offset, dtype=np.float64), np.asarray(swing, dtype=np.float64)
    if offset.shape != (len(JOINT_NAMES_29),) or swing.shape != (len(JOINT_NAMES_29),):
        raise ClipError(f"clip '{clip.name}': a style needs an offset and a swing for each of the "
                        f"{len(JOINT_NAMES_29)} joints")
    if not (np.isfinite(offset).all() and np.isfinite(swing).all()) or (swing < 0).any():
        raise ClipError(f"clip '{clip.name}': a style's offsets must be finite and its swings >= 0")
    mean = clip.joint_pos.mean(0, keepdims=True)
    lower, upper = _limits_29()
    # within the joint's limits, or as far out as the clip itself already went (retargeted takes may)
    joint_pos = np.clip(mean + (clip.joint_pos - mean) * swing + offset, np.minimum(lower, clip.joint_pos),
                        np.maximum(upper, clip.joint_pos))
    joint_vel = clip.joint_vel * swing
    return MotionClip(name=name, fps=clip.fps, root_pos=clip.root_pos, root_quat=clip.root_quat,
                      joint_pos=joint_pos, root_lin_vel=clip.root_lin_vel, root_ang_vel=clip.root_ang_vel,
                      joint_vel=joint_vel, source=f"{clip.source} [style]")


def style_variants(clip: MotionClip, count: int, seed: int = 0,
                   styles: tuple[JointStyle, ...] = DEFAULT_STYLES) -> list[MotionClip]:
    """``count`` variants of ``clip``, ``<name>@style<k>``, each with its own draw of every group's offsets and
    swings. The draws depend on ``seed`` and the clip's name only, so a run gets the same variants on resume."""
    if count < 0:
        raise ValueError(f"a clip's number of style variants must be >= 0, got {count}")
    rng = np.random.default_rng([seed, *clip.name.encode()])
    variants = []
    for k in range(count):
        offset, swing = np.zeros(len(JOINT_NAMES_29)), np.ones(len(JOINT_NAMES_29))
        for style in styles:
            idx = [i for i, n in enumerate(JOINT_NAMES_29)
                   if any(part in n for part in style.joints) and "wrist" not in n]
            offset[idx] = rng.uniform(-style.offset, style.offset, len(idx))
            swing[idx] = rng.uniform(1.0 - style.swing, 1.0 + style.swing, len(idx))
        variants.append(restyled(clip, offset, swing, f"{clip.name}{STYLED_MARK}{k}"))
    return variants
