"""A library of reference clips held as flat tensors, sampled in batch at continuous times.

Per frame it stores what rewards, goals and resets need: root pose and velocities, the 23 controlled
joints and their velocities, and world poses and velocities of the tracked bodies (forward kinematics with
the wrists frozen, as on the simulated robot). Sampling interpolates linearly between frames, with slerp
for rotations. Per-clip sampling weights are what hard-negative mining updates.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from bfm.motion.clip import ClipError, MotionClip, finite_difference, load_clip, quat_finite_difference
from bfm.robot import G1
from bfm.rotations import quat_slerp

_REPO_ROOT = Path(__file__).resolve().parents[2]
SPLITS_FILE = _REPO_ROOT / "motions" / "splits.json"


@dataclasses.dataclass
class ReferenceState:
    """A batch of reference frames; world frame, quaternions wxyz, tracked bodies in G1.tracked_bodies order."""

    root_pos: torch.Tensor  # (N, 3)
    root_quat: torch.Tensor  # (N, 4)
    root_lin_vel: torch.Tensor  # (N, 3)
    root_ang_vel: torch.Tensor  # (N, 3)
    joint_pos: torch.Tensor  # (N, 23)
    joint_vel: torch.Tensor  # (N, 23)
    body_pos: torch.Tensor  # (N, B, 3)
    body_quat: torch.Tensor  # (N, B, 4)
    body_lin_vel: torch.Tensor  # (N, B, 3)
    body_ang_vel: torch.Tensor  # (N, B, 3)

    def index(self, idx: torch.Tensor | slice) -> ReferenceState:
        return ReferenceState(**{f.name: getattr(self, f.name)[idx] for f in dataclasses.fields(self)})


_LINEAR_FIELDS = ("root_pos", "root_lin_vel", "root_ang_vel", "joint_pos", "joint_vel",
                  "body_pos", "body_lin_vel", "body_ang_vel")
_ROTATION_FIELDS = ("root_quat", "body_quat")


def g1_kinematics():
    from bfm.kinematics import G1Kinematics

    return G1Kinematics.from_assets(freeze_wrists=True)


def reference_frames(clip: MotionClip, kinematics) -> dict[str, np.ndarray]:
    """Per-frame arrays of one clip (numpy, float64) for the library."""
    body_pos, body_quat = kinematics.body_poses(clip.root_pos, clip.root_quat, clip.joint_pos)
    tracked = G1.body_index(G1.tracked_bodies)
    body_pos, body_quat = body_pos[:, tracked], body_quat[:, tracked]
    frames = clip.num_frames
    body_lin_vel = finite_difference(body_pos.reshape(frames, -1), clip.fps).reshape(body_pos.shape)
    body_ang_vel = np.stack(
        [quat_finite_difference(body_quat[:, b], clip.fps) for b in range(body_quat.shape[1])], axis=1
    )
    controlled = G1.controlled_in_29
    return {
        "root_pos": clip.root_pos, "root_quat": clip.root_quat,
        "root_lin_vel": clip.root_lin_vel, "root_ang_vel": clip.root_ang_vel,
        "joint_pos": clip.joint_pos[:, controlled], "joint_vel": clip.joint_vel[:, controlled],
        "body_pos": body_pos, "body_quat": body_quat,
        "body_lin_vel": body_lin_vel, "body_ang_vel": body_ang_vel,
    }


@dataclasses.dataclass
class FrameTables:
    """The library's frames packed for sampling: one table of linear fields, one of rotations."""

    linear: torch.Tensor  # (frames, sum of linear sizes)
    rot: torch.Tensor  # (frames, rotations, 4)
    shapes: dict[str, tuple[int, ...]]

    @classmethod
    def pack(cls, frames: dict[str, np.ndarray], device: torch.device) -> FrameTables:
        total = frames["root_pos"].shape[0]
        linear = np.concatenate([frames[key].reshape(total, -1) for key in _LINEAR_FIELDS], 1)
        rot = np.concatenate([frames[key].reshape(total, -1, 4) for key in _ROTATION_FIELDS], 1)
        return cls(torch.as_tensor(linear, dtype=torch.float32, device=device),
                   torch.as_tensor(rot, dtype=torch.float32, device=device),
                   {key: frames[key].shape[1:] for key in frames})

    @classmethod
    def of_clip(cls, clip: MotionClip, kinematics=None, device: str | torch.device = "cpu") -> FrameTables:
        """One clip's tables (its forward kinematics): what an upload worker hands back."""
        return cls.pack(reference_frames(clip, kinematics or g1_kinematics()), torch.device(device))

    @property
    def linear_sizes(self) -> list[int]:
        return [int(np.prod(self.shapes[key])) for key in _LINEAR_FIELDS]

    @property
    def rot_sizes(self) -> list[int]:
        return [int(np.prod(self.shapes[key])) // 4 for key in _ROTATION_FIELDS]


class MotionLibrary:
    def __init__(self, clips: list[MotionClip], kinematics=None, device: str | torch.device = "cpu",
                 tables: FrameTables | None = None):
        if not clips:
            raise ClipError("a motion library needs at least one clip")
        names = [c.name for c in clips]
        if len(set(names)) != len(names):
            raise ClipError(f"clip names must be unique, got repeats in {names}")
        self.device = torch.device(device)
        self.clips = clips
        self.names = names
        if tables is None:
            kinematics = kinematics or g1_kinematics()
            per_clip = [reference_frames(c, kinematics) for c in clips]
            tables = FrameTables.pack({key: np.concatenate([p[key] for p in per_clip]) for key in per_clip[0]},
                                  self.device)
        # Two packed tables so that sampling is one gather and one interpolation for each kind.
        self._tables = tables
        self._shapes = tables.shapes
        self._linear, self._rot = tables.linear, tables.rot
        self._linear_sizes, self._rot_sizes = tables.linear_sizes, tables.rot_sizes
        counts = np.array([c.num_frames for c in clips])
        self.num_frames = torch.as_tensor(counts, device=self.device)
        self.start = torch.as_tensor(np.concatenate([[0], np.cumsum(counts)[:-1]]), device=self.device)
        self.fps = torch.as_tensor([c.fps for c in clips], dtype=torch.float32, device=self.device)
        self.duration = torch.as_tensor([c.duration for c in clips], dtype=torch.float32, device=self.device)
        self.weights = torch.ones(len(clips), dtype=torch.float32, device=self.device)
        # Clips whose episodes always start at their first frame (an entry from standing is there to show
        # its start); the others start anywhere (reference state initialisation).
        self.from_start = torch.zeros(len(clips), dtype=torch.bool, device=self.device)

    # --- growing and shrinking (an interactive library: only the changed clip costs anything) -------
    def appended(self, clip: MotionClip, frames: FrameTables | None = None, kinematics=None) -> MotionLibrary:
        """This library with one more clip at the end; only that clip's kinematics are computed (or come
        as ``frames``, packed elsewhere with ``FrameTables.of_clip``). Weights carry over."""
        if clip.name in self.names:
            raise ClipError(f"a clip named '{clip.name}' is already in the library")
        new = frames if frames is not None else FrameTables.of_clip(clip, kinematics, self.device)
        if new.shapes != self._shapes or len(new.linear) != clip.num_frames:
            raise ClipError(f"clip '{clip.name}': its frames do not match the library's layout")
        tables = FrameTables(torch.cat((self._linear, new.linear)), torch.cat((self._rot, new.rot)), self._shapes)
        library = MotionLibrary(self.clips + [clip], device=self.device, tables=tables)
        library.weights[:-1] = self.weights
        return library

    def without(self, name: str) -> MotionLibrary:
        """This library less one clip (the others keep their order, frames and weights)."""
        c = self.clip_index(name)
        if self.num_clips == 1:
            raise ClipError("a motion library needs at least one clip")
        first, end = int(self.start[c]), int(self.start[c] + self.num_frames[c])
        keep = torch.cat((torch.arange(first), torch.arange(end, len(self._linear))))
        tables = FrameTables(self._linear[keep], self._rot[keep], self._shapes)
        library = MotionLibrary(self.clips[:c] + self.clips[c + 1:], device=self.device, tables=tables)
        library.weights = torch.cat((self.weights[:c], self.weights[c + 1:]))
        return library

    # --- construction -----------------------------------------------------------------------------
    @classmethod
    def from_files(cls, paths: list[str | Path], **kwargs) -> MotionLibrary:
        return cls([load_clip(p) for p in paths], **kwargs)

    @classmethod
    def from_split(cls, split: str = "train", motion_dir: str | Path | None = None, **kwargs) -> MotionLibrary:
        paths = split_paths(split, motion_dir)
        return cls.from_files(paths, **kwargs)

    def windowed(self, seconds: float, stride: float) -> MotionLibrary:
        """A library of every clip's windows (``MotionClip.windows``): long clips judged in parts, each part
        started from its reference state."""
        return MotionLibrary([w for clip in self.clips for w in clip.windows(seconds, stride)], device=self.device)

    def with_mirrors(self, names: tuple[str, ...] | list[str]) -> MotionLibrary:
        """This library plus the left-right mirror of each named clip (``("all",)``: of every clip)."""
        from bfm.motion.mirror import mirror_clip

        chosen = list(self.names) if tuple(names) == ("all",) else list(names)
        unknown = [n for n in chosen if n not in self.names]
        if unknown:
            raise KeyError(f"cannot mirror unknown clips {unknown}; the library has {self.names}")
        return MotionLibrary(self.clips + [mirror_clip(self.clips[self.names.index(n)]) for n in chosen],
                             device=self.device)

    @property
    def num_clips(self) -> int:
        return len(self.clips)

    def clip_index(self, name: str) -> int:
        if name not in self.names:
            raise KeyError(f"unknown clip '{name}'; the library has {self.names}")
        return self.names.index(name)

    # --- sampling ---------------------------------------------------------------------------------
    def sample_clips(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        probs = self.weights / self.weights.sum()
        return torch.multinomial(probs, n, replacement=True, generator=generator)

    def sample_times(self, clip_ids: torch.Tensor, generator: torch.Generator | None = None,
                     end_margin: float = 0.0) -> torch.Tensor:
        """Uniform start times in [0, duration - end_margin] (reference state initialisation); 0 for the
        clips marked ``from_start``."""
        u = torch.rand(clip_ids.shape, generator=generator, device=self.device)
        times = u * (self.duration[clip_ids] - end_margin).clamp_min(0.0)
        return torch.where(self.from_start[clip_ids], torch.zeros_like(times), times)

    def state(self, clip_ids: torch.Tensor, times: torch.Tensor) -> ReferenceState:
        """Reference at continuous times (clamped to each clip's end), interpolated between frames."""
        frame = (times * self.fps[clip_ids]).clamp_min(0.0)
        last = (self.num_frames[clip_ids] - 1).to(frame.dtype)
        frame = torch.minimum(frame, last)
        f0 = frame.floor().long()
        f1 = torch.minimum(f0 + 1, self.num_frames[clip_ids] - 1)
        blend = (frame - f0.to(frame.dtype)).unsqueeze(-1)
        i0 = self.start[clip_ids] + f0
        i1 = self.start[clip_ids] + f1
        n = clip_ids.shape[0]
        lin0, lin1 = self._linear[i0], self._linear[i1]
        linear = lin0 + (lin1 - lin0) * blend
        rot = quat_slerp(self._rot[i0], self._rot[i1], blend.unsqueeze(-1))
        out = {}
        for key, part in zip(_LINEAR_FIELDS, torch.split(linear, self._linear_sizes, dim=1), strict=True):
            out[key] = part.reshape(n, *self._shapes[key])
        for key, part in zip(_ROTATION_FIELDS, torch.split(rot, self._rot_sizes, dim=1), strict=True):
            out[key] = part.reshape(n, *self._shapes[key])
        return ReferenceState(**out)

    def matching_times(self, clip_ids: torch.Tensor, times: torch.Tensor, joint_pos: torch.Tensor,
                       joint_vel: torch.Tensor, window_s: float, joints: torch.Tensor,
                       velocity_weight: float = 0.01) -> torch.Tensor:
        """(N,) for each clip and time, the time within ``window_s`` of it (whole frames, inside the clip) whose
        pose of ``joints`` is nearest the given one (N, num_joints): the squared angle error plus
        ``velocity_weight`` times the squared velocity error, which tells a leg swinging forward from one
        swinging back through the same angle. The current time wins ties."""
        fps = self.fps[clip_ids]
        reach = int(np.ceil(window_s * float(fps.max())))
        steps = torch.arange(-reach, reach + 1, device=self.device)
        now = torch.round(times * fps).long()
        frames = now[:, None] + steps[None]
        last = (self.num_frames[clip_ids] - 1)[:, None]
        inside = (frames >= 0) & (frames <= last) & (steps[None].abs() <= window_s * fps[:, None] + 1e-6)
        rows = self.start[clip_ids][:, None] + frames.clamp(min=0).minimum(last)
        # joint_pos and joint_vel lie side by side in the linear table: gather only their columns
        sizes = dict(zip(_LINEAR_FIELDS, self._linear_sizes, strict=True))
        first, nj = sum(sizes[k] for k in _LINEAR_FIELDS[:_LINEAR_FIELDS.index("joint_pos")]), sizes["joint_pos"]
        table = self._linear[:, first:first + 2 * nj][rows]  # (N, K, 2 * num_joints)
        pos, vel = table[..., :nj][..., joints], table[..., nj:][..., joints]
        cost = ((pos - joint_pos[:, None, joints]) ** 2).sum(-1)
        cost = cost + velocity_weight * ((vel - joint_vel[:, None, joints]) ** 2).sum(-1)
        cost = torch.where(inside, cost, torch.inf)
        cost[:, reach] -= 1e-6  # ties stay where they are
        best = frames.gather(1, cost.argmin(-1, keepdim=True)).squeeze(-1)
        return torch.where(best == now, times, best.to(times.dtype) / fps)

    def ended(self, clip_ids: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
        return times >= self.duration[clip_ids]

    # --- hard-negative mining ---------------------------------------------------------------------
    def update_weights(self, failed: torch.Tensor, up: float = 2.0, down: float = 0.5,
                       floor: float = 0.05, ceiling: float = 50.0) -> None:
        """Multiply a failed clip's weight by ``up`` and a tracked one's by ``down`` (paper III.C).

        ``failed`` is a bool per clip, or the share of its evaluated worlds that failed: the factor is then
        up^share x down^(1 - share), the geometric mean of the factors its worlds would give one by one."""
        self.weights = mined_weights(self.weights, failed.to(self.device), up, down, floor, ceiling)

    def set_enabled(self, enabled: torch.Tensor) -> None:
        """Filtered clips get weight zero (they stay in the library and in the record)."""
        self.weights = torch.where(enabled.to(self.device, torch.bool), self.weights, torch.zeros_like(self.weights))
        if self.weights.sum() <= 0:
            raise ValueError("every clip has been filtered out; nothing left to sample")


def mined_weights(weights: torch.Tensor, failed: torch.Tensor, up: float, down: float, floor: float,
                  ceiling: float) -> torch.Tensor:
    """Hard-negative mining's step (``MotionLibrary.update_weights``): each weight times up^share x
    down^(1 - share), ``failed`` its failed share (or bool), clamped to [floor, ceiling]."""
    share = failed.to(weights.dtype)
    if ((share < 0) | (share > 1)).any():
        raise ValueError("failed shares must lie in [0, 1]")
    factor = torch.pow(up, share) * torch.pow(down, 1.0 - share)
    return (weights * factor).clamp(floor, ceiling)


def load_splits(path: Path = SPLITS_FILE) -> dict:
    return json.loads(Path(path).read_text())


def acceptance_clips(path: Path = SPLITS_FILE) -> set[str]:
    """The proxy's acceptance clips: the locomotion and turning clips of motions/splits.json."""
    categories = load_splits(path)["categories"]
    return set(categories["locomotion"]) | set(categories["turning"])


def split_paths(split: str, motion_dir: str | Path | None = None) -> list[Path]:
    """Clip files of a named split of the fetched clips: 'train', 'test' or 'all'."""
    from bfm.assets import require_assets

    directory = Path(motion_dir) if motion_dir is not None else require_assets().motion_dir
    files = sorted(directory.glob("*.npz"))
    if not files:
        raise ClipError(f"no clips in {directory}: run `bfm assets fetch`")
    if split == "all" or motion_dir is not None:  # the documented split names only the fetched clips
        return files
    test = set(load_splits()["test"])
    if split == "test":
        chosen = [f for f in files if f.stem in test]
    elif split == "train":
        chosen = [f for f in files if f.stem not in test]
    else:
        raise ValueError(f"unknown split '{split}': use train, test or all")
    if not chosen:
        raise ClipError(f"split '{split}' has no clips in {directory}")
    return chosen
