"""What an uploaded clip must be before it joins the library: every array's type and shape read from the
npz headers (nothing is decompressed before its size is known), then the clip's values in the ranges a
G1 motion can have. Messages name the field and the bound, never a server path or the file's bytes."""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

import numpy as np

from bfm.motion.clip import ClipError, MotionClip
from bfm.robot import JOINT_NAMES_29, G1Description

MAX_UPLOAD_BYTES = 20 * 1024 * 1024
MAX_UNPACKED_BYTES = 256 * 1024 * 1024
MAX_FRAMES = 30_000  # ten minutes at 50 fps
FPS_RANGE = (10.0, 500.0)
JOINT_MARGIN_RAD = 0.2  # retargeted and captured clips graze the limits; physics copes with this much
MAX_ROOT_XY_M, ROOT_Z_RANGE_M = 1000.0, (-0.5, 3.0)
MAX_SPEED = {"root_lin_vel": 20.0, "root_ang_vel": 50.0, "joint_vel": 100.0}  # m/s, rad/s, rad/s
_G1_29 = G1Description(joint_names=JOINT_NAMES_29)
JOINT_LOWER, JOINT_UPPER = _G1_29.joint_lower - JOINT_MARGIN_RAD, _G1_29.joint_upper + JOINT_MARGIN_RAD

_STRINGS = {"name", "source", "joint_names"}
_NUMBERS = {"format", "fps", "root_pos", "root_quat", "joint_pos", "joint_vel", "root_lin_vel", "root_ang_vel",
            "body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w"}
_FRAMES_FIRST = _NUMBERS - {"format", "fps"}


def _headers(path: Path) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shape and dtype of each array of an npz, from the headers alone."""
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
            if len(members) > 32 or sum(m.file_size for m in members) > MAX_UNPACKED_BYTES:
                raise ClipError(f"the npz unpacks to more than {MAX_UNPACKED_BYTES // 2**20} MB or 32 arrays")
            found = {}
            for member in members:
                with archive.open(member) as f:
                    major, _ = np.lib.format.read_magic(f)
                    read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
                    shape, _, dtype = read(f)
                found[member.filename.removesuffix(".npy")] = (shape, dtype)
            return found
    except ClipError:
        raise
    except Exception:
        raise ClipError("not a readable npz file (a zip of .npy arrays, as numpy.savez writes)") from None


def check_npz(path: Path) -> None:
    """Types and sizes of a clip file's arrays; raises ClipError naming the first field that is wrong."""
    for key, (shape, dtype) in _headers(path).items():
        if key in _STRINGS:
            if dtype.kind != "U" or len(shape) > 1 or (shape and shape[0] > len(JOINT_NAMES_29)):
                raise ClipError(f"'{key}' must be text (joint_names: at most {len(JOINT_NAMES_29)} names)")
        elif key in _NUMBERS:
            if dtype.kind not in "iuf":
                raise ClipError(f"'{key}' must hold numbers (integer or float), not {dtype.kind!r} data")
            if key in ("format", "fps") and int(np.prod(shape)) != 1:
                raise ClipError(f"'{key}' must be one number")
            if key in _FRAMES_FIRST and (len(shape) < 2 or not 2 <= shape[0] <= MAX_FRAMES):
                raise ClipError(f"'{key}' must have between 2 and {MAX_FRAMES} frames (shape (T, ...))")


def check_clip(clip: MotionClip) -> None:
    """Values a G1 clip can have; raises ClipError naming the field and its range."""
    low, high = FPS_RANGE
    if not low <= clip.fps <= high:
        raise ClipError(f"'fps' must be between {low:g} and {high:g}")
    if clip.num_frames > MAX_FRAMES:
        raise ClipError(f"a clip has at most {MAX_FRAMES} frames")
    out = (clip.joint_pos < JOINT_LOWER) | (clip.joint_pos > JOINT_UPPER)
    if out.any():
        frame, joint = np.argwhere(out)[0]
        raise ClipError(f"'joint_pos': {JOINT_NAMES_29[joint]} at frame {frame} is outside its limits "
                        f"[{JOINT_LOWER[joint]:.2f}, {JOINT_UPPER[joint]:.2f}] rad (the G1's range plus "
                        f"{JOINT_MARGIN_RAD} rad)")
    if np.abs(clip.root_pos[:, :2]).max() > MAX_ROOT_XY_M or not (
            ROOT_Z_RANGE_M[0] <= clip.root_pos[:, 2].min() and clip.root_pos[:, 2].max() <= ROOT_Z_RANGE_M[1]):
        raise ClipError(f"'root_pos' must stay within {MAX_ROOT_XY_M:g} m horizontally and between "
                        f"{ROOT_Z_RANGE_M[0]:g} and {ROOT_Z_RANGE_M[1]:g} m high")
    for key, limit in MAX_SPEED.items():
        if np.abs(getattr(clip, key)).max() > limit:
            raise ClipError(f"'{key}' must stay within ±{limit:g} (SI units)")


_BVH_FRAMES = re.compile(rb"Frames:\s*(\d+)")
_BVH_FRAME_TIME = re.compile(rb"Frame Time:\s*([-+0-9.eE]+)")


def check_bvh(data: bytes) -> None:
    """Frame count and rate of a BVH capture before it is retargeted (seconds per thousand frames)."""
    frames, frame_time = _BVH_FRAMES.search(data), _BVH_FRAME_TIME.search(data)
    if frames and int(frames.group(1)) > MAX_FRAMES:
        raise ClipError(f"a BVH capture has at most {MAX_FRAMES} frames")
    if frame_time:
        try:
            fps = 1.0 / float(frame_time.group(1))
        except (ValueError, ZeroDivisionError):
            fps = 0.0
        if not FPS_RANGE[0] <= fps <= FPS_RANGE[1]:
            raise ClipError(f"'Frame Time' must give between {FPS_RANGE[0]:g} and {FPS_RANGE[1]:g} frames per second")
