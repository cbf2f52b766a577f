"""The project's clip format: one npz per clip, validated on load.

Keys: ``format`` (version), ``name``, ``source``, ``fps`` (scalar), ``root_pos`` (T, 3, metres, world, z up),
``root_quat`` (T, 4, w x y z), ``joint_names`` (J,), ``joint_pos`` (T, J, radians) and optionally
``root_lin_vel`` (T, 3, world), ``root_ang_vel`` (T, 3, world) and ``joint_vel`` (T, J). Missing
velocities are derived by finite differences. Joints may be any subset of the G1's 29 that includes the
23 controlled ones, in any order; absent wrist joints are taken as frozen at zero.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from bfm.robot import G1, JOINT_NAMES, JOINT_NAMES_29, STAND_ROOT_HEIGHT

FORMAT_VERSION = 1
_MIN_FRAMES = 2


class ClipError(ValueError):
    """A clip file or array that cannot be used; the message names the problem and the clip."""


STANDING_NAME = "standing"  # the clip of standing still in the default pose (``standing_clip``)
RETIMED_MARK = "@x"  # a retimed take's name: <clip>@x<factor>
STRIDED_MARK = "@s"  # a stride-scaled take's name: <clip>@s<factor>
REVERSED_MARK = "@reversed"  # a take played backwards in time: <clip>@reversed
# Joints whose swing a stride-scaled take keeps whole: the waist carries the trunk's lean, the wrists are frozen
_STRIDE_KEPT = tuple(i for i, name in enumerate(JOINT_NAMES_29)
                     if name.startswith(("waist", "left_wrist", "right_wrist")))


@dataclasses.dataclass
class MotionClip:
    name: str
    fps: float
    root_pos: np.ndarray  # (T, 3)
    root_quat: np.ndarray  # (T, 4) wxyz
    joint_pos: np.ndarray  # (T, 29) in JOINT_NAMES_29 order
    root_lin_vel: np.ndarray | None = None  # (T, 3) world
    root_ang_vel: np.ndarray | None = None  # (T, 3) world
    joint_vel: np.ndarray | None = None  # (T, 29)
    source: str = ""

    def __post_init__(self) -> None:
        self.validate()
        if self.joint_vel is None:
            self.joint_vel = finite_difference(self.joint_pos, self.fps)
        if self.root_lin_vel is None:
            self.root_lin_vel = finite_difference(self.root_pos, self.fps)
        if self.root_ang_vel is None:
            self.root_ang_vel = quat_finite_difference(self.root_quat, self.fps)

    @property
    def num_frames(self) -> int:
        return int(self.root_pos.shape[0])

    @property
    def duration(self) -> float:
        return (self.num_frames - 1) / self.fps

    def validate(self) -> None:
        where = f"clip '{self.name}'"
        if not np.isfinite(self.fps) or self.fps <= 0:
            raise ClipError(f"{where}: fps must be a positive number, got {self.fps}")
        shapes = {"root_pos": (3,), "root_quat": (4,), "joint_pos": (len(JOINT_NAMES_29),)}
        optional = {"root_lin_vel": (3,), "root_ang_vel": (3,), "joint_vel": (len(JOINT_NAMES_29),)}
        frames = None
        for key, tail in {**shapes, **optional}.items():
            value = getattr(self, key)
            if value is None:
                if key in shapes:
                    raise ClipError(f"{where}: missing '{key}'")
                continue
            value = np.asarray(value, dtype=np.float64)
            setattr(self, key, value)
            if value.ndim != 2 or value.shape[1:] != tail:
                raise ClipError(f"{where}: '{key}' must have shape (T, {tail[0]}), got {value.shape}")
            if frames is None:
                frames = value.shape[0]
            elif value.shape[0] != frames:
                raise ClipError(f"{where}: '{key}' has {value.shape[0]} frames, expected {frames}")
            if not np.all(np.isfinite(value)):
                bad = int(np.argwhere(~np.isfinite(value))[0, 0])
                raise ClipError(f"{where}: '{key}' has a NaN or infinite value (first at frame {bad})")
        if frames < _MIN_FRAMES:
            raise ClipError(f"{where}: needs at least {_MIN_FRAMES} frames, got {frames}")
        norms = np.linalg.norm(self.root_quat, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-2):
            bad = int(np.argmax(np.abs(norms - 1.0)))
            raise ClipError(f"{where}: root_quat is not unit length (norm {norms[bad]:.3f} at frame {bad})")
        self.root_quat = self.root_quat / norms[:, None]

    def window(self, start_s: float, seconds: float) -> MotionClip:
        """The part of this clip from ``start_s`` lasting ``seconds`` (to the clip's end if it ends first),
        its own velocities kept, named ``<name>@<start>s``: an evaluation from the reference state there."""
        if not (np.isfinite(start_s) and np.isfinite(seconds)) or start_s < 0 or seconds <= 0:
            raise ClipError(f"clip '{self.name}': a window needs a start >= 0 and a positive length")
        first = int(round(start_s * self.fps))
        if first >= self.num_frames - 1:
            raise ClipError(f"clip '{self.name}' ({self.duration:.2f} s) has no window starting at {start_s} s")
        last = min(first + int(round(seconds * self.fps)), self.num_frames - 1)
        part = slice(first, last + 1)
        return MotionClip(name=f"{self.name}@{start_s:g}s", fps=self.fps, root_pos=self.root_pos[part],
                          root_quat=self.root_quat[part], joint_pos=self.joint_pos[part],
                          root_lin_vel=self.root_lin_vel[part], root_ang_vel=self.root_ang_vel[part],
                          joint_vel=self.joint_vel[part], source=f"{self.source} [{start_s:g} s + {seconds:g} s]")

    def windows(self, seconds: float, stride: float) -> list[MotionClip]:
        """Every window of ``seconds`` that fits in the clip, one starting each ``stride`` s (a clip shorter
        than one window is its only window)."""
        if not (np.isfinite(stride) and stride > 0):
            raise ClipError("the stride between windows must be a positive number of seconds")
        count = max(int(np.floor((self.duration - seconds) / stride + 1e-9)) + 1, 1)
        return [self.window(k * stride, seconds) for k in range(count)]

    def retimed(self, factor: float) -> MotionClip:
        """The same motion played ``factor`` times as fast (the same poses, a higher frame rate, velocities
        scaled), named ``<name>@x<factor>``: a faster or slower take of the same gait."""
        if not (np.isfinite(factor) and factor > 0):
            raise ClipError(f"clip '{self.name}': a retiming factor must be a positive number, got {factor}")
        return MotionClip(name=f"{self.name}{RETIMED_MARK}{factor:g}", fps=self.fps * factor, root_pos=self.root_pos,
                          root_quat=self.root_quat, joint_pos=self.joint_pos,
                          root_lin_vel=self.root_lin_vel * factor, root_ang_vel=self.root_ang_vel * factor,
                          joint_vel=self.joint_vel * factor, source=f"{self.source} [x{factor:g}]")

    def reversed(self) -> MotionClip:
        """The same motion played backwards in time (frames in reverse order, every velocity negated), named
        ``<name>@reversed``: a walk forward becomes a walk backward in the same style, a forward jog a backward
        one at its speed. The shipped proxy tracks the reversed takes of the train split's straight walks and
        of its backward jog (47-68 mm, randomisation off) and follows the reversed forward jog, a backward jog
        up to 2.4 m/s where the fetched backward jogs reach 1.7-1.9, for 303 of its 400 steps."""
        return MotionClip(name=f"{self.name}{REVERSED_MARK}", fps=self.fps, root_pos=self.root_pos[::-1].copy(),
                          root_quat=self.root_quat[::-1].copy(), joint_pos=self.joint_pos[::-1].copy(),
                          root_lin_vel=-self.root_lin_vel[::-1], root_ang_vel=-self.root_ang_vel[::-1],
                          joint_vel=-self.joint_vel[::-1], source=f"{self.source} [reversed]")

    def strided(self, factor: float) -> MotionClip:
        """The same gait with strides ``factor`` times as long at the same cadence, named
        ``<name>@s<factor>``: each leg and arm joint's swing about its mean over the clip scaled by
        ``factor``, and the root's travel on the floor too (its height and heading as they were), so a
        stance foot stays about where it was put. A walk at 0.81 m/s becomes one at 0.49 m/s for 0.6, a
        speed no fetched take walks at; played slower instead (``retimed``), the same walk stretches each
        single-support phase and the shipped proxy falls on it (x0.4-0.7), where it tracks the strided
        takes of the four straight walks at 32-85 mm for factors 0.5-0.75, and their entries from standing at
        37-84 mm (randomisation off)."""
        if not (np.isfinite(factor) and 0 < factor <= 1):
            raise ClipError(f"clip '{self.name}': a stride factor must be in (0, 1], got {factor}")
        scale = np.full(len(JOINT_NAMES_29), factor)
        scale[list(_STRIDE_KEPT)] = 1.0
        mean = self.joint_pos.mean(0, keepdims=True)
        root_pos = self.root_pos.copy()
        root_pos[:, :2] = root_pos[:1, :2] + factor * (root_pos[:, :2] - root_pos[:1, :2])
        root_lin_vel = self.root_lin_vel.copy()
        root_lin_vel[:, :2] *= factor
        return MotionClip(name=f"{self.name}{STRIDED_MARK}{factor:g}", fps=self.fps, root_pos=root_pos,
                          root_quat=self.root_quat, joint_pos=mean + (self.joint_pos - mean) * scale,
                          root_lin_vel=root_lin_vel, root_ang_vel=self.root_ang_vel,
                          joint_vel=self.joint_vel * scale, source=f"{self.source} [strides x{factor:g}]")

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path,
            format=np.int64(FORMAT_VERSION),
            name=np.str_(self.name),
            source=np.str_(self.source),
            fps=np.float64(self.fps),
            root_pos=self.root_pos.astype(np.float32),
            root_quat=self.root_quat.astype(np.float32),
            joint_names=np.array(JOINT_NAMES_29),
            joint_pos=self.joint_pos.astype(np.float32),
            joint_vel=self.joint_vel.astype(np.float32),
            root_lin_vel=self.root_lin_vel.astype(np.float32),
            root_ang_vel=self.root_ang_vel.astype(np.float32),
        )
        return path

    def slice(self, start: int, stop: int) -> MotionClip:
        sl = slice(start, stop)
        return MotionClip(
            name=self.name, fps=self.fps, root_pos=self.root_pos[sl], root_quat=self.root_quat[sl],
            joint_pos=self.joint_pos[sl], root_lin_vel=self.root_lin_vel[sl],
            root_ang_vel=self.root_ang_vel[sl], joint_vel=self.joint_vel[sl], source=self.source,
        )


def reorder_joints(values: np.ndarray, names: list[str], where: str) -> np.ndarray:
    """Map (T, J) values in the order ``names`` onto (T, 29); absent wrists become zero (frozen)."""
    unknown = [n for n in names if n not in JOINT_NAMES_29]
    if unknown:
        raise ClipError(f"{where}: unknown joint names {unknown[:5]} (the G1's joints are listed in bfm.robot)")
    if len(set(names)) != len(names):
        raise ClipError(f"{where}: joint names are repeated")
    missing = [n for n in JOINT_NAMES if n not in names]
    if missing:
        raise ClipError(f"{where}: controlled joints missing from the clip: {missing[:5]}")
    if values.ndim != 2 or values.shape[1] != len(names):
        raise ClipError(f"{where}: joint_pos must have shape (T, {len(names)}) for its {len(names)} joint names, "
                        f"got {values.shape}")
    out = np.zeros((values.shape[0], len(JOINT_NAMES_29)))
    out[:, [JOINT_NAMES_29.index(n) for n in names]] = values
    return out


def load_clip(path: str | Path) -> MotionClip:
    """Load a clip in the project's format, or raise ClipError naming what is wrong."""
    path = Path(path)
    where = f"clip file {path}"
    if not path.exists():
        raise ClipError(f"{where}: no such file")
    try:
        data = np.load(path, allow_pickle=False)
        keys = set(data.files)
    except Exception as exc:  # zip or npy corruption
        raise ClipError(f"{where}: not a readable npz file ({exc})") from exc
    if "body_pos_w" in keys and "root_pos" not in keys:
        return import_mjlab_clip(path)
    required = {"fps", "root_pos", "root_quat", "joint_pos"}
    if not required <= keys:
        raise ClipError(f"{where}: missing keys {sorted(required - keys)}")
    names = [str(n) for n in data["joint_names"]] if "joint_names" in keys else list(JOINT_NAMES_29)
    fps = float(np.asarray(data["fps"]).reshape(-1)[0])
    joint_pos = reorder_joints(np.asarray(data["joint_pos"], dtype=np.float64), names, where)
    joint_vel = None
    if "joint_vel" in keys:
        joint_vel = reorder_joints(np.asarray(data["joint_vel"], dtype=np.float64), names, where)
    name = str(data["name"]) if "name" in keys else path.stem
    return MotionClip(
        name=name,
        fps=fps,
        root_pos=np.asarray(data["root_pos"]),
        root_quat=np.asarray(data["root_quat"]),
        joint_pos=joint_pos,
        root_lin_vel=np.asarray(data["root_lin_vel"]) if "root_lin_vel" in keys else None,
        root_ang_vel=np.asarray(data["root_ang_vel"]) if "root_ang_vel" in keys else None,
        joint_vel=joint_vel,
        source=str(data["source"]) if "source" in keys else str(path),
    )


def import_mjlab_clip(path: str | Path, name: str | None = None) -> MotionClip:
    """Read a clip in the mjlab / BeyondMimic layout (joint_pos, joint_vel, body_*_w; body 0 = pelvis)."""
    path = Path(path)
    where = f"mjlab clip {path}"
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise ClipError(f"{where}: not a readable npz file ({exc})") from exc
    required = {"fps", "joint_pos", "body_pos_w", "body_quat_w"}
    if not required <= set(data.files):
        raise ClipError(f"{where}: missing keys {sorted(required - set(data.files))}")
    body_pos = np.asarray(data["body_pos_w"], dtype=np.float64)
    body_quat = np.asarray(data["body_quat_w"], dtype=np.float64)
    if body_pos.ndim != 3 or body_pos.shape[-1] != 3 or body_quat.shape[:2] != body_pos.shape[:2]:
        raise ClipError(f"{where}: body_pos_w / body_quat_w must be (T, B, 3) / (T, B, 4)")
    joint_pos = np.asarray(data["joint_pos"], dtype=np.float64)
    if joint_pos.ndim != 2 or joint_pos.shape[1] != len(JOINT_NAMES_29):
        raise ClipError(f"{where}: joint_pos must be (T, 29) in the G1's MJCF joint order, got {joint_pos.shape}")
    has_vel = "body_lin_vel_w" in data.files and "body_ang_vel_w" in data.files
    return MotionClip(
        name=name or path.stem,
        fps=float(np.asarray(data["fps"]).reshape(-1)[0]),
        root_pos=body_pos[:, 0],
        root_quat=body_quat[:, 0],
        joint_pos=joint_pos,
        joint_vel=np.asarray(data["joint_vel"], dtype=np.float64) if "joint_vel" in data.files else None,
        root_lin_vel=np.asarray(data["body_lin_vel_w"], dtype=np.float64)[:, 0] if has_vel else None,
        root_ang_vel=np.asarray(data["body_ang_vel_w"], dtype=np.float64)[:, 0] if has_vel else None,
        source=f"mjlab layout: {path.name}",
    )


def standing_clip(seconds: float = 6.0, fps: float = 50.0) -> MotionClip:
    """Standing still in the G1's default pose at the origin (the fetched clips have no standing take)."""
    frames = int(seconds * fps) + 1
    joints = np.zeros((frames, 29))
    joints[:, G1.controlled_in_29] = G1.default_joint_pos
    return MotionClip(name=STANDING_NAME, fps=fps, root_pos=np.tile([0.0, 0.0, STAND_ROOT_HEIGHT], (frames, 1)),
                      root_quat=np.tile([1.0, 0.0, 0.0, 0.0], (frames, 1)), joint_pos=joints,
                      source="default pose")


TURNING_MARK = "turning_on_the_spot@"  # a turn on the spot's name: turning_on_the_spot@<rate>


def turning_clip(rate: float, seconds: float = 10.0, ramp_s: float = 1.0, fps: float = 50.0) -> MotionClip:
    """Standing in the default pose at the origin while the heading turns at ``rate`` (rad/s, + to the left),
    reached from standing still over ``ramp_s``: a turn on the spot as a velocity command asks for one, at
    rates the fetched turns do not hold (they turn right only, at 0.6-1.6 rad/s, for a few seconds). The
    legs keep the default pose; the tracker steps to follow the heading. Named ``turning_on_the_spot@<rate>``."""
    if not (np.isfinite(rate) and seconds > 0 and ramp_s > 0):
        raise ClipError(f"a turn on the spot needs a finite rate and positive seconds and ramp, got {rate}, "
                        f"{seconds}, {ramp_s}")
    still = standing_clip(seconds, fps)
    t = np.arange(still.num_frames) / fps
    yaw = rate * np.where(t < ramp_s, 0.5 * t * t / ramp_s, t - 0.5 * ramp_s)
    quat = np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], -1)
    return MotionClip(name=f"{TURNING_MARK}{rate:+g}", fps=fps, root_pos=still.root_pos, root_quat=quat,
                      joint_pos=still.joint_pos, source=f"default pose turning at {rate:g} rad/s")


REACHING_MARK = "reaching@"  # a reach from standing's name: reaching@<pose>_<side>

# Arm poses (joint angles, rad) a reach goes to from the default pose: the VR hand targets a user drags, which
# the fetched clips (walks, jogs, turns, a fall and get-up: arms swinging at the sides) never hold. Negative
# shoulder pitch raises the arm forward; the right arm's roll is negative outwards; left poses are mirrors.
# The hand rises 0.22 m (forward_low), 0.44 m (forward), 0.2 m (side, across). Higher the teacher does not
# follow: with a shoulder pitch of -1.8 to -2.4 (hand 0.55-0.63 m up) it lost every arm and both within 3-4 s.
REACH_POSES: dict[str, dict[str, float]] = {
    "forward_low": {"shoulder_pitch": -0.6, "elbow": 0.3},
    "forward": {"shoulder_pitch": -1.3, "elbow": 0.2},
    "side": {"shoulder_roll": -1.2, "elbow": 0.3},
    "across": {"shoulder_pitch": -1.0, "shoulder_yaw": 0.6, "elbow": 0.9},
}


def reaching_clip(pose: str, side: str, seconds: float = 10.0, reach_s: float = 1.0, hold_s: float = 4.0,
                  fps: float = 50.0) -> MotionClip:
    """Standing in the default pose at the origin while one arm (``side`` "left" or "right") or both ("both")
    goes to a pose of REACH_POSES in ``reach_s`` (smoothstep) after 1 s, holds it ``hold_s`` and comes back as
    fast: a hand raised by a VR target. Named ``reaching@<pose>_<side>``."""
    if pose not in REACH_POSES or side not in ("left", "right", "both"):
        raise ClipError(f"a reach needs a pose of {sorted(REACH_POSES)} and a side (left, right or both), got "
                        f"{pose!r}, {side!r}")
    if not (reach_s > 0 and hold_s >= 0 and seconds >= 1.0 + 2 * reach_s + hold_s):
        raise ClipError(f"a reach of {reach_s} s each way held {hold_s} s does not fit in {seconds} s")
    still = standing_clip(seconds, fps)
    t = np.arange(still.num_frames) / fps
    up = np.clip((t - 1.0) / reach_s, 0.0, 1.0)
    down = np.clip((t - 1.0 - reach_s - hold_s) / reach_s, 0.0, 1.0)
    amount = up * up * (3 - 2 * up) - down * down * (3 - 2 * down)  # 0 -> 1, held, -> 0, each a smoothstep
    from bfm.motion.mirror import JOINT_MIRROR_SIGN  # mirror.py builds on this module

    joints = still.joint_pos.copy()
    for arm in (("left", "right") if side == "both" else (side,)):
        for joint, angle in REACH_POSES[pose].items():
            index = JOINT_NAMES_29.index(f"{arm}_{joint}_joint")
            # the poses are the right arm's; the left arm's are their reflection (bfm.motion.mirror)
            target = angle if arm == "right" else angle * JOINT_MIRROR_SIGN[index]
            joints[:, index] += amount * (target - joints[:, index])
    return MotionClip(name=f"{REACHING_MARK}{pose}_{side}", fps=fps, root_pos=still.root_pos,
                      root_quat=still.root_quat, joint_pos=joints,
                      source=f"default pose, {side} arm{'s' if side == 'both' else ''} reaching {pose}")


def finite_difference(x: np.ndarray, fps: float) -> np.ndarray:
    """Central differences inside, one-sided at the ends (numpy.gradient), per second."""
    return np.gradient(np.asarray(x, dtype=np.float64), 1.0 / fps, axis=0)


def quat_finite_difference(q: np.ndarray, fps: float) -> np.ndarray:
    """World angular velocity from a (T, 4) wxyz sequence, by central differences."""
    q = np.asarray(q, dtype=np.float64)
    # Make the sequence sign-continuous so differences do not flip through the double cover.
    q = q.copy()
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    prev = np.concatenate([q[:1], q[:-1]])
    nxt = np.concatenate([q[1:], q[-1:]])
    steps = np.full((len(q), 1), 2.0)
    steps[0] = steps[-1] = 1.0
    dq = _quat_mul_np(nxt, _quat_conj_np(prev))
    dq = np.where(dq[:, :1] < 0, -dq, dq)
    sin_half = np.linalg.norm(dq[:, 1:], axis=1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, dq[:, :1])
    axis = np.where(sin_half > 1e-12, dq[:, 1:] / np.maximum(sin_half, 1e-12), 0.0)
    return axis * angle * fps / steps


def _quat_conj_np(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def _quat_mul_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
         aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw), axis=-1)
