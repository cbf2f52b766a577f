"""A clip out to the mjlab / BeyondMimic layout, with all 30 bodies by forward kinematics (the reverse of
``bfm.motion.clip.import_mjlab_clip``). Apart from the clip format so that reading clips needs no kinematics."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bfm.kinematics import G1Kinematics
from bfm.motion.clip import MotionClip, finite_difference, quat_finite_difference


def export_mjlab_clip(clip: MotionClip, path: str | Path) -> Path:
    """Write a clip in the mjlab / BeyondMimic layout, with all 30 bodies by forward kinematics."""
    kin = G1Kinematics.from_assets(freeze_wrists=False)
    body_pos, body_quat = kin.body_poses(clip.root_pos, clip.root_quat, clip.joint_pos)
    body_lin_vel = finite_difference(body_pos.reshape(clip.num_frames, -1), clip.fps).reshape(body_pos.shape)
    body_ang_vel = np.stack(
        [quat_finite_difference(body_quat[:, b], clip.fps) for b in range(body_quat.shape[1])], axis=1
    )
    body_lin_vel[:, 0] = clip.root_lin_vel
    body_ang_vel[:, 0] = clip.root_ang_vel
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        fps=np.array([clip.fps]),
        joint_pos=clip.joint_pos.astype(np.float32),
        joint_vel=clip.joint_vel.astype(np.float32),
        body_pos_w=body_pos.astype(np.float32),
        body_quat_w=body_quat.astype(np.float32),
        body_lin_vel_w=body_lin_vel.astype(np.float32),
        body_ang_vel_w=body_ang_vel.astype(np.float32),
    )
    return path
