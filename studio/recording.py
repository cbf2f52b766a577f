"""Recordings of what the simulated robot did, and the folder that keeps them.

The session appends one frame per control tick (50 fps): the root pose and the 23 controlled joints, with
the goal the controls asked for, the mask in effect and the latent that drove it (NaN without a latent
model). A recording stops growing at ``MAX_FRAMES``. Saved, it is a clip in the project's npz format
(``bfm.motion.clip``; wrists frozen at zero) with those arrays beside the clip's own, so it loads as a
clip, can join the library, and still says what made it; it downloads as that npz, as CSV, as BVH on the
G1's skeleton or in mjlab's npz layout.
"""

from __future__ import annotations

import dataclasses
import io
import re
import time
from pathlib import Path

import numpy as np
import torch

from bfm.interface import INTERFACE
from bfm.motion.clip import MotionClip
from bfm.robot import G1, JOINT_NAMES_29
from bfm.rotations import quat_rotate
from studio.session_errors import ConflictError

MAX_FRAMES = 30_000  # ten minutes at 50 fps, about 30 MB in memory
MAX_RECORDINGS = 50  # kept in the folder at once
NAME_PATTERN = r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,79}$"  # no leading dot: those are the folder's own files
NAME = re.compile(NAME_PATTERN)
CONTROL_KEYS = ("goal", "mask", "latent")


class RecordingError(ValueError):
    """A recording request that cannot be done (no such recording, the folder full); nothing changed."""


@dataclasses.dataclass
class Recorder:
    """Frames gathered while recording; ``add`` is called by the session's tick under its lock."""

    fps: float
    started: float = dataclasses.field(default_factory=time.time)
    qpos: list = dataclasses.field(default_factory=list)  # root pose (7) and controlled joints (23)
    # the simulator's velocities (root linear in the world, angular in the root's frame, joints): a reset
    # within the take (a fall, a stand) jumps the pose, and differencing across it gave velocities that no
    # loader accepts (a quarter turn in one frame is 78 rad/s)
    qvel: list = dataclasses.field(default_factory=list)
    goal: list = dataclasses.field(default_factory=list)
    mask: list = dataclasses.field(default_factory=list)
    latent: list = dataclasses.field(default_factory=list)
    latent_dim: int = 0
    told_full: bool = False  # the session said once that the limit was reached

    @property
    def frames(self) -> int:
        return len(self.qpos)

    @property
    def full(self) -> bool:
        return self.frames >= MAX_FRAMES

    def add(self, qpos: np.ndarray, qvel: np.ndarray, goal: np.ndarray, mask: np.ndarray,
            latent: np.ndarray | None) -> None:
        if self.full:
            return
        self.qpos.append(np.asarray(qpos, dtype=np.float32).copy())
        self.qvel.append(np.asarray(qvel, dtype=np.float32).copy())
        self.goal.append(np.asarray(goal, dtype=np.float32).copy())
        self.mask.append(np.asarray(mask, dtype=bool).copy())
        if latent is not None:
            self.latent_dim = len(latent)
        self.latent.append(None if latent is None else np.asarray(latent, dtype=np.float32).copy())

    def to_clip(self, name: str) -> tuple[MotionClip, dict[str, np.ndarray]]:
        """The recorded motion as a clip, and the control arrays that drove it (per frame)."""
        if self.frames < 2:
            raise RecordingError("a recording needs at least two frames (record a little longer)")
        qpos, qvel = np.stack(self.qpos).astype(np.float64), np.stack(self.qvel).astype(np.float64)
        joints, joint_vel = np.zeros((self.frames, len(JOINT_NAMES_29))), np.zeros((self.frames, len(JOINT_NAMES_29)))
        joints[:, G1.controlled_in_29] = qpos[:, 7:]
        joint_vel[:, G1.controlled_in_29] = qvel[:, 6:]
        root_quat = qpos[:, 3:7] / np.linalg.norm(qpos[:, 3:7], axis=-1, keepdims=True)
        # the free joint's angular velocity is in the root's frame; a clip's is in the world
        ang_vel = quat_rotate(torch.from_numpy(root_quat), torch.from_numpy(qvel[:, 3:6])).numpy()
        clip = MotionClip(name=name, fps=self.fps, root_pos=qpos[:, :3], root_quat=root_quat, joint_pos=joints,
                          root_lin_vel=qvel[:, :3], root_ang_vel=ang_vel,
                          joint_vel=joint_vel, source="recorded in BFM Studio")
        empty = np.full(max(self.latent_dim, 1), np.nan, dtype=np.float32)
        controls = {"goal": np.stack(self.goal), "mask": np.stack(self.mask),
                    "latent": np.stack([empty if z is None else z for z in self.latent])}
        return clip, controls


def csv_bytes(clip: MotionClip) -> bytes:
    """Time, root position and quaternion (w x y z), then the 29 joint angles (radians), one row a frame."""
    header = ["time", "root_x", "root_y", "root_z", "root_qw", "root_qx", "root_qy", "root_qz", *JOINT_NAMES_29]
    times = np.arange(clip.num_frames)[:, None] / clip.fps
    table = np.hstack((times, clip.root_pos, clip.root_quat, clip.joint_pos))
    out = io.StringIO()
    np.savetxt(out, table, delimiter=",", fmt="%.6f", header=",".join(header), comments="")
    return out.getvalue().encode()


def bvh_bytes(clip: MotionClip) -> bytes:
    """The clip on the G1's skeleton as BVH text (``bfm.motion.bvh_export``)."""
    from bfm.motion.bvh_export import clip_to_bvh
    from bfm.retarget.bvh import format_bvh

    return format_bvh(clip_to_bvh(clip)).encode()


def mjlab_bytes(clip: MotionClip) -> bytes:
    """The clip in the mjlab / BeyondMimic npz layout (``bfm.motion.export``)."""
    import tempfile

    from bfm.motion.export import export_mjlab_clip

    with tempfile.TemporaryDirectory() as folder:
        return export_mjlab_clip(clip, Path(folder) / "clip.npz").read_bytes()


class SessionRecording:
    """Recording in the session: start, stop (the recorder is handed back, to keep or drop) and one frame a
    tick. Part of ``Session``: its methods act on the session's state under its lock."""

    recorder: Recorder | None  # the recording in progress

    def start_recording(self) -> None:
        """Record every tick from the next one on (root pose, joints, goal, mask, latent)."""
        with self.lock:
            if self.recorder is not None:
                raise ConflictError("already recording: stop the recording first")
            self.recorder = Recorder(fps=1.0 / self.dt)
            self._event("recording", "recording started")
            self._changed()

    def stop_recording(self) -> Recorder:
        with self.lock:
            if self.recorder is None:
                raise ConflictError("not recording: start a recording first")
            recorder, self.recorder = self.recorder, None
            self._event("recording", f"recording stopped after {recorder.frames} frames")
            self._changed()
            return recorder

    def _record(self) -> None:
        recorder = self.recorder
        backend = self.env.backend
        recorder.add(backend.qpos[0], backend.qvel[0], self.last_goal.numpy(), self.controls.mask, self.z)
        if recorder.full and not recorder.told_full:
            recorder.told_full = True
            self._event("recording", f"the recording reached its {recorder.frames} frames: stop it to keep it")


class RecordingStore:
    """The recordings folder: ``<name>.npz`` each, in the project's clip format plus the control arrays."""

    def __init__(self, folder: Path):
        self.folder = folder

    def path(self, name: str) -> Path:
        if not NAME.match(name):
            raise RecordingError("a recording name has 1 to 80 letters, digits, '_', '.' or '-', not starting with '.'")
        return self.folder / f"{name}.npz"

    def names(self) -> list[str]:
        return sorted(p.stem for p in self.folder.glob("[!.]*.npz")) if self.folder.is_dir() else []

    def save(self, recorder: Recorder, name: str) -> dict:
        target = self.path(name)
        if target.exists():
            raise RecordingError(f"a recording named '{name}' already exists")
        if len(self.names()) >= MAX_RECORDINGS:
            raise RecordingError(f"{MAX_RECORDINGS} recordings are kept at most: delete one first")
        clip, controls = recorder.to_clip(name)
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = self.folder / f".{name}.saving.npz"
        clip.save(tmp)
        with np.load(tmp) as data:
            arrays = dict(data)
        np.savez_compressed(tmp, **arrays, **controls, mask_names=np.array([e.name for e in INTERFACE.elements]))
        tmp.replace(target)
        return self.info(name)

    def load(self, name: str) -> tuple[MotionClip, dict[str, np.ndarray]]:
        from bfm.motion.clip import load_clip

        path = self.path(name)
        if not path.is_file():
            raise KeyError(f"no recording '{name}'")
        with np.load(path) as data:
            controls = {k: data[k] for k in CONTROL_KEYS if k in data.files}
        return load_clip(path), controls

    def info(self, name: str) -> dict:
        path = self.path(name)
        if not path.is_file():
            raise KeyError(f"no recording '{name}'")
        with np.load(path) as data:
            frames, fps = int(data["root_pos"].shape[0]), float(data["fps"])
        return {"name": name, "frames": frames, "fps": fps, "seconds": round((frames - 1) / fps, 3),
                "bytes": path.stat().st_size}

    def delete(self, name: str) -> None:
        path = self.path(name)
        if not path.is_file():
            raise KeyError(f"no recording '{name}'")
        path.unlink()
