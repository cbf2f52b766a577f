"""A BVH (BioVision Hierarchy) reader and writer, with the skeleton's forward kinematics.

Written here rather than taken from PyPI: the candidates seen were either unmaintained (``bvh`` 0.3, 2017,
no kinematics), heavy (``bvhtools`` pulls raylib, matplotlib, pillow, pyyaml) or object-per-frame and slow
on a 7,000-frame capture (``bvhio``: one glm transform object per joint and frame, paths only, no bytes).
Reading is one tokenising pass plus numpy; every malformed input raises ``BvhError`` naming the line.

Conventions (the common ones; BVH has no normative spec):
- Rotation channels are Euler angles in degrees, composed in the order listed: ``Zrotation Yrotation
  Xrotation`` is R = Rz @ Ry @ Rx, mapping child-frame vectors into the parent frame.
- Position channels, where present, replace the joint's OFFSET (the root's OFFSET is usually its first
  frame's position, as in LAFAN1).
- A joint's world position is its parent's position plus the parent's world rotation applied to its
  (possibly position-channel) offset.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np

from bfm.motion.clip import ClipError

_AXES = {"X": 0, "Y": 1, "Z": 2}
_CHANNELS = {f"{a}{kind}" for a in "XYZ" for kind in ("position", "rotation")}
_TOKEN = re.compile(r"\S+")


class BvhError(ClipError):
    """A BVH file that cannot be read; the message names the file, the line and what was expected."""


@dataclasses.dataclass(frozen=True)
class BvhJoint:
    name: str
    parent: int  # index into Bvh.joints; -1 for the root
    offset: np.ndarray  # (3,) in the file's units, in the parent's frame
    channels: tuple[str, ...]
    end_site: np.ndarray | None = None  # (3,) offset of an End Site child, if any


@dataclasses.dataclass
class Bvh:
    """A parsed BVH file: the joint tree (parents before children) and the raw channel values."""

    joints: list[BvhJoint]
    frame_time: float
    motion: np.ndarray  # (T, C) channel values in file order
    name: str = "bvh"

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def parents(self) -> np.ndarray:
        return np.array([j.parent for j in self.joints])

    @property
    def offsets(self) -> np.ndarray:
        return np.stack([j.offset for j in self.joints])

    @property
    def fps(self) -> float:
        """1 / frame time, snapped to a whole number when the file's frame time is one rounded
        (LAFAN1 writes 0.033333 for 30 fps)."""
        fps = 1.0 / self.frame_time
        return float(round(fps)) if abs(fps - round(fps)) < 1e-4 * fps else fps

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    def channel_slices(self) -> list[slice]:
        out, start = [], 0
        for joint in self.joints:
            out.append(slice(start, start + len(joint.channels)))
            start += len(joint.channels)
        return out

    def local_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame local rotations (T, J, 3, 3) and translations (T, J, 3) of every joint."""
        frames, count = self.num_frames, len(self.joints)
        rotations = np.broadcast_to(np.eye(3), (frames, count, 3, 3)).copy()
        translations = np.broadcast_to(self.offsets, (frames, count, 3)).copy()
        for j, (joint, sl) in enumerate(zip(self.joints, self.channel_slices(), strict=True)):
            values = self.motion[:, sl]
            for c, channel in enumerate(joint.channels):
                axis = _AXES[channel[0]]
                if channel.endswith("position"):
                    translations[:, j, axis] = values[:, c]
                else:
                    rotations[:, j] = rotations[:, j] @ axis_rotation(axis, np.radians(values[:, c]))
        return rotations, translations


def axis_rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) about coordinate axis 0, 1 or 2 by angles (N,) in radians."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(np.shape(angle) + (3, 3))
    i, k = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1.0
    out[..., i, i] = c
    out[..., k, k] = c
    out[..., i, k] = -s
    out[..., k, i] = s
    return out


def forward_kinematics(
    parents: np.ndarray, rotations: np.ndarray, translations: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World positions (T, J, 3) and rotations (T, J, 3, 3) from local ones; parents precede children."""
    positions = np.empty(translations.shape)
    world = np.empty(rotations.shape)
    for j, p in enumerate(parents):
        if p < 0:
            world[:, j] = rotations[:, j]
            positions[:, j] = translations[:, j]
        else:
            world[:, j] = world[:, p] @ rotations[:, j]
            positions[:, j] = positions[:, p] + np.einsum("tab,tb->ta", world[:, p], translations[:, j])
    return positions, world


class _Lines:
    """Hierarchy lines as token lists with their line numbers, for error messages."""

    def __init__(self, text: str, where: str):
        self.lines = text.splitlines()
        self.where = where
        self.i = 0

    def next(self, expect: str) -> tuple[list[str], int]:
        while self.i < len(self.lines):
            tokens = self.lines[self.i].split()
            self.i += 1
            if tokens:
                return tokens, self.i
        raise BvhError(f"{self.where}: file ends early (truncated?) while expecting {expect}")

    def fail(self, line: int, message: str) -> BvhError:
        return BvhError(f"{self.where}, line {line}: {message}")


def _floats(lines: _Lines, tokens: list[str], line: int, count: int, what: str) -> np.ndarray:
    if len(tokens) != count + 1:
        raise lines.fail(line, f"{what} needs {count} numbers, got {len(tokens) - 1}: {' '.join(tokens)}")
    try:
        return np.array([float(t) for t in tokens[1:]])
    except ValueError:
        raise lines.fail(line, f"{what} has a value that is not a number: {' '.join(tokens)}") from None


def _parse_joint(lines: _Lines, name: str, parent: int, joints: list[BvhJoint]) -> None:
    tokens, line = lines.next(f"'{{' after joint '{name}'")
    if tokens != ["{"]:
        raise lines.fail(line, f"expected '{{' to open joint '{name}', got {' '.join(tokens)}")
    tokens, line = lines.next(f"OFFSET of joint '{name}'")
    if tokens[0] != "OFFSET":
        raise lines.fail(line, f"expected OFFSET for joint '{name}', got {tokens[0]}")
    offset = _floats(lines, tokens, line, 3, "OFFSET")
    tokens, line = lines.next(f"CHANNELS of joint '{name}'")
    if tokens[0] != "CHANNELS" or len(tokens) < 2:
        raise lines.fail(line, f"expected CHANNELS for joint '{name}', got {' '.join(tokens)}")
    try:
        declared = int(tokens[1])
    except ValueError:
        raise lines.fail(line, f"channel count of joint '{name}' is not an integer: {tokens[1]}") from None
    channels = tuple(tokens[2:])
    if declared != len(channels):
        raise lines.fail(line, f"joint '{name}' declares {declared} channels but names {len(channels)}: "
                               f"{' '.join(channels)}")
    unknown = [c for c in channels if c not in _CHANNELS]
    if unknown or len(set(channels)) != len(channels):
        raise lines.fail(line, f"joint '{name}' has unknown or repeated channels {unknown or channels} "
                               "(expected Xposition..Zposition, Xrotation..Zrotation)")
    if any(j.name == name for j in joints):
        raise lines.fail(line, f"joint name '{name}' is used twice")
    index = len(joints)
    joints.append(BvhJoint(name, parent, offset, channels))
    while True:
        tokens, line = lines.next(f"JOINT, End Site or '}}' inside joint '{name}'")
        if tokens == ["}"]:
            return
        if tokens[0] == "JOINT" and len(tokens) == 2:
            _parse_joint(lines, tokens[1], index, joints)
        elif tokens[:2] == ["End", "Site"]:
            tokens, line = lines.next("'{' of End Site")
            if tokens != ["{"]:
                raise lines.fail(line, f"expected '{{' after End Site, got {' '.join(tokens)}")
            tokens, line = lines.next("OFFSET of End Site")
            if tokens[0] != "OFFSET":
                raise lines.fail(line, f"expected OFFSET in End Site, got {tokens[0]}")
            end = _floats(lines, tokens, line, 3, "OFFSET")
            tokens, line = lines.next("'}' of End Site")
            if tokens != ["}"]:
                raise lines.fail(line, f"expected '}}' to close End Site, got {' '.join(tokens)}")
            joints[index] = dataclasses.replace(joints[index], end_site=end)
        else:
            raise lines.fail(line, f"unexpected '{' '.join(tokens)}' inside joint '{name}'")


def _header_value(lines: _Lines, label: list[str], what: str) -> tuple[str, int]:
    tokens, line = lines.next(what)
    if tokens[: len(label)] != label or len(tokens) != len(label) + 1:
        raise lines.fail(line, f"expected '{' '.join(label)} <value>', got {' '.join(tokens)}")
    return tokens[-1], line


def parse_bvh(source: str | bytes | Path, name: str | None = None) -> Bvh:
    """Parse BVH text, bytes or a file path. Raises BvhError with the line for anything malformed."""
    if isinstance(source, Path) or (isinstance(source, str) and "\n" not in source and source.strip()
                                    and not source.lstrip().startswith("HIERARCHY")):
        path = Path(source)
        if not path.exists():
            raise BvhError(f"BVH file {path}: no such file")
        where, text = f"BVH file {path}", path.read_bytes()
        name = name or path.stem
    else:
        where, text = f"BVH '{name or 'input'}'", source
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8-sig")
        except UnicodeDecodeError:
            text = text.decode("latin-1")
    lines = _Lines(text, where)
    tokens, line = lines.next("HIERARCHY")
    if tokens != ["HIERARCHY"]:
        raise lines.fail(line, f"a BVH file starts with HIERARCHY, got {' '.join(tokens)[:40]}")
    tokens, line = lines.next("ROOT")
    if tokens[0] != "ROOT" or len(tokens) != 2:
        raise lines.fail(line, f"expected 'ROOT <name>', got {' '.join(tokens)}")
    joints: list[BvhJoint] = []
    _parse_joint(lines, tokens[1], -1, joints)
    tokens, line = lines.next("MOTION")
    if tokens != ["MOTION"]:
        raise lines.fail(line, f"expected MOTION after the hierarchy, got {' '.join(tokens)} "
                               "(a second ROOT is not supported)")
    value, line = _header_value(lines, ["Frames:"], "'Frames: N'")
    try:
        frames = int(value)
    except ValueError:
        raise lines.fail(line, f"frame count is not an integer: {value}") from None
    value, line = _header_value(lines, ["Frame", "Time:"], "'Frame Time: seconds'")
    try:
        frame_time = float(value)
    except ValueError:
        raise lines.fail(line, f"frame time is not a number: {value}") from None
    if not np.isfinite(frame_time) or frame_time <= 0:
        raise lines.fail(line, f"frame time must be positive, got {frame_time}")
    if frames < 1:
        raise lines.fail(line, f"the file declares {frames} frames; at least 1 is needed")
    motion = _parse_motion(lines, frames, sum(len(j.channels) for j in joints))
    return Bvh(joints=joints, frame_time=frame_time, motion=motion, name=name or "bvh")


def _parse_motion(lines: _Lines, frames: int, channels: int) -> np.ndarray:
    first = lines.i  # 0-based index of the first line after 'Frame Time'
    rows = [(i, row) for i, row in enumerate(lines.lines[first:], start=first + 1) if row.strip()]
    if len(rows) < frames:
        raise BvhError(f"{lines.where}: truncated: the header declares {frames} frames but "
                       f"{len(rows)} frame lines follow")
    if len(rows) > frames:
        raise BvhError(f"{lines.where}, line {rows[frames][0]}: {len(rows) - frames} more frame lines than "
                       f"the {frames} the header declares")
    counts = np.array([len(_TOKEN.findall(row)) for _, row in rows])
    bad = np.flatnonzero(counts != channels)
    if bad.size:
        i = int(bad[0])
        raise BvhError(f"{lines.where}, line {rows[i][0]}: frame {i} has {counts[i]} values but the hierarchy "
                       f"declares {channels} channels (wrong channel count or a truncated line)")
    try:
        motion = np.array(" ".join(row for _, row in rows).split(), dtype=np.float64)
    except ValueError:
        bad_row = next(i for i, (_, row) in enumerate(rows) if not _all_numbers(row))
        raise BvhError(f"{lines.where}, line {rows[bad_row][0]}: frame {bad_row} has a value that is not a "
                       "number") from None
    motion = motion.reshape(frames, channels)
    if not np.all(np.isfinite(motion)):
        i = int(np.argwhere(~np.isfinite(motion))[0, 0])
        raise BvhError(f"{lines.where}, line {rows[i][0]}: frame {i} has a NaN or infinite value")
    return motion


def _all_numbers(row: str) -> bool:
    try:
        [float(t) for t in row.split()]
    except ValueError:
        return False
    return True


def format_bvh(bvh: Bvh, precision: int = 6) -> str:
    """BVH text for a parsed (or built) Bvh; ``parse_bvh(format_bvh(b))`` gives ``b`` back."""
    children: dict[int, list[int]] = {i: [] for i in range(len(bvh.joints))}
    for i, joint in enumerate(bvh.joints):
        if joint.parent >= 0:
            children[joint.parent].append(i)
    out, order = ["HIERARCHY"], []

    def number(v: np.ndarray) -> str:
        return " ".join(f"{x:.{precision}f}" for x in v)

    def write(i: int, depth: int) -> None:
        joint, pad = bvh.joints[i], "\t" * depth
        order.append(i)
        out.append(f"{pad}{'ROOT' if joint.parent < 0 else 'JOINT'} {joint.name}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET {number(joint.offset)}")
        out.append(f"{pad}\tCHANNELS {len(joint.channels)} {' '.join(joint.channels)}")
        for child in children[i]:
            write(child, depth + 1)
        if joint.end_site is not None:
            out.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {number(joint.end_site)}", f"{pad}\t}}"])
        out.append(f"{pad}}}")

    write(0, 0)
    slices = bvh.channel_slices()
    motion = np.concatenate([bvh.motion[:, slices[i]] for i in order], axis=1)  # columns in written order
    out += ["MOTION", f"Frames: {bvh.num_frames}", f"Frame Time: {bvh.frame_time:.8f}"]
    out += [number(row) for row in motion]
    return "\n".join(out) + "\n"
