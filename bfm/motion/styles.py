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
legs' pitch joints, the knees and the ankles stay as they are, so the feet keep their contacts. A variant may also
bend its legs (``leg_bent``: the test takes of the jogs stand up to 0.14 rad deeper in the knees): the knees, hips
and ankles move together and the root is lowered by what the feet rose. And it may be played faster or slower
(``style_variants``' ``retime``: the test takes walk and jog 10-25% faster or slower, at another cadence, than
the train takes of the same motions), so that posture, bend and pace vary together as another performer's do.
"""

from __future__ import annotations

import dataclasses
import functools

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


# The joints a leg bend moves: the knee by the bend, the hip's and the ankle's pitch each by half of it the other
# way, so the foot keeps its pitch to the pelvis.
_BEND_SHARES = {"hip_pitch": -0.5, "knee": 1.0, "ankle_pitch": -0.5}
_FEET = ("left_ankle_roll_link", "right_ankle_roll_link")


@functools.lru_cache(maxsize=1)
def _fetched_kinematics():
    """The fetched G1's kinematics, built once per process for every bend."""
    from bfm.kinematics import G1Kinematics

    return G1Kinematics.from_assets()


def leg_bent(clip: MotionClip, bend: float, name: str, kinematics=None) -> MotionClip:
    """``clip`` with both knees bent ``bend`` rad more (less where negative), hips and ankles pitched back by
    half of it each, within the joints' limits, and the root lowered at every frame by what its lower foot
    rose, so the feet keep meeting the floor; the root's vertical velocity follows. ``kinematics``: a
    ``G1Kinematics`` (default: the fetched robot's)."""
    from bfm.robot import BODY_NAMES

    if not np.isfinite(bend):
        raise ClipError(f"clip '{clip.name}': a leg bend must be finite, got {bend}")
    offset = np.zeros(len(JOINT_NAMES_29))
    for i, joint in enumerate(JOINT_NAMES_29):
        offset[i] = next((share * bend for part, share in _BEND_SHARES.items() if part in joint), 0.0)
    bent = restyled(clip, offset, np.ones(len(JOINT_NAMES_29)), name)
    kinematics = kinematics if kinematics is not None else _fetched_kinematics()
    feet = [BODY_NAMES.index(f) for f in _FEET]
    before = kinematics.body_poses(clip.root_pos, clip.root_quat, clip.joint_pos)[0][:, feet, 2].min(-1)
    after = kinematics.body_poses(clip.root_pos, clip.root_quat, bent.joint_pos)[0][:, feet, 2].min(-1)
    drop = after - before  # (T,) how far the lower foot rose with the bend
    root_pos = clip.root_pos.copy()
    root_pos[:, 2] -= drop
    root_lin_vel = clip.root_lin_vel.copy()
    root_lin_vel[:, 2] -= np.gradient(drop, 1.0 / clip.fps) if len(drop) > 1 else 0.0
    return MotionClip(name=name, fps=clip.fps, root_pos=root_pos, root_quat=clip.root_quat,
                      joint_pos=bent.joint_pos, root_lin_vel=root_lin_vel, root_ang_vel=clip.root_ang_vel,
                      joint_vel=bent.joint_vel, source=f"{clip.source} [leg bend]")


def _checked_range(value: tuple[float, float], what: str, positive: bool = False) -> tuple[float, float]:
    low, high = value
    if not (np.isfinite(low) and np.isfinite(high) and low <= high) or (positive and low <= 0):
        raise ValueError(f"{what} must be a finite range (low, high){' of positive numbers' if positive else ''}, "
                         f"got {value}")
    return float(low), float(high)


def style_variants(clip: MotionClip, count: int, seed: int = 0,
                   styles: tuple[JointStyle, ...] = DEFAULT_STYLES, leg_bend: tuple[float, float] = (0.0, 0.0),
                   retime: tuple[float, float] = (1.0, 1.0), kinematics=None) -> list[MotionClip]:
    """``count`` variants of ``clip``, ``<name>@style<k>``, each with its own draw of every group's offsets and
    swings; where ``leg_bend`` spans a range, a leg bend drawn from it (``leg_bent``); where ``retime`` does,
    played at a speed factor drawn from it (``MotionClip.retimed``: poses as they were, velocities scaled). The
    draws depend on ``seed`` and the clip's name only, so a run gets the same variants on resume; bends and
    speeds come from streams of their own, so the other draws are those of variants without them."""
    if count < 0:
        raise ValueError(f"a clip's number of style variants must be >= 0, got {count}")
    low, high = _checked_range(leg_bend, "leg_bend")
    slow, fast = _checked_range(retime, "retime", positive=True)
    rng = np.random.default_rng([seed, *clip.name.encode()])
    bends = np.random.default_rng([seed, 1, *clip.name.encode()]).uniform(low, high, count)
    speeds = np.random.default_rng([seed, 2, *clip.name.encode()]).uniform(slow, fast, count)
    variants = []
    for k in range(count):
        offset, swing = np.zeros(len(JOINT_NAMES_29)), np.ones(len(JOINT_NAMES_29))
        for style in styles:
            idx = [i for i, n in enumerate(JOINT_NAMES_29)
                   if any(part in n for part in style.joints) and "wrist" not in n]
            offset[idx] = rng.uniform(-style.offset, style.offset, len(idx))
            swing[idx] = rng.uniform(1.0 - style.swing, 1.0 + style.swing, len(idx))
        variant = restyled(clip, offset, swing, f"{clip.name}{STYLED_MARK}{k}")
        if (low, high) != (0.0, 0.0):
            variant = leg_bent(variant, float(bends[k]), variant.name, kinematics)
        if (slow, fast) != (1.0, 1.0):
            variant = dataclasses.replace(variant.retimed(float(speeds[k])), name=variant.name)
        variants.append(variant)
    return variants
