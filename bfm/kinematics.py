"""Forward kinematics of the G1 with Pinocchio, batched over frames for reference clips.

Pinocchio's floating base is (x, y, z, qx, qy, qz, qw); MuJoCo's and ours is (w, x, y, z): conversions
happen only here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

from bfm.robot import BODY_NAMES, FROZEN_JOINTS, JOINT_NAMES_29


class G1Kinematics:
    def __init__(self, mjcf_path: str | Path, freeze_wrists: bool = True):
        self.model = pin.buildModelFromMJCF(str(mjcf_path))
        self.data = self.model.createData()
        self.freeze_wrists = freeze_wrists
        names = list(self.model.names)
        # q index of each of the 29 joints, in our order.
        self._q_index = np.array([self.model.idx_qs[names.index(j)] for j in JOINT_NAMES_29])
        self._frozen = np.array([JOINT_NAMES_29.index(j) for j in FROZEN_JOINTS])
        self._frame_ids = [self.model.getFrameId(b, pin.BODY) for b in BODY_NAMES]

    @classmethod
    def from_assets(cls, freeze_wrists: bool = True) -> G1Kinematics:
        from bfm.assets import require_assets

        return cls(require_assets().robot_xml, freeze_wrists=freeze_wrists)

    def configuration(self, root_pos: np.ndarray, root_quat_wxyz: np.ndarray, joint_pos_29: np.ndarray) -> np.ndarray:
        q = np.zeros(self.model.nq)
        q[:3] = root_pos
        q[3:6] = root_quat_wxyz[1:]
        q[6] = root_quat_wxyz[0]
        joints = np.array(joint_pos_29, dtype=np.float64)
        if self.freeze_wrists:
            joints[self._frozen] = 0.0
        q[self._q_index] = joints
        return q

    def body_poses(
        self, root_pos: np.ndarray, root_quat: np.ndarray, joint_pos_29: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """World positions (T, 30, 3) and quaternions (T, 30, 4, wxyz) of BODY_NAMES for T frames."""
        root_pos = np.atleast_2d(root_pos)
        root_quat = np.atleast_2d(root_quat)
        joint_pos_29 = np.atleast_2d(joint_pos_29)
        frames = root_pos.shape[0]
        pos = np.empty((frames, len(BODY_NAMES), 3))
        quat = np.empty((frames, len(BODY_NAMES), 4))
        for t in range(frames):  # offline (clip loading), not a hot path; ~20 µs a frame
            q = self.configuration(root_pos[t], root_quat[t], joint_pos_29[t])
            pin.framesForwardKinematics(self.model, self.data, q)
            for b, fid in enumerate(self._frame_ids):
                placement = self.data.oMf[fid]
                pos[t, b] = placement.translation
                xyzw = pin.Quaternion(placement.rotation).coeffs()
                quat[t, b] = (xyzw[3], xyzw[0], xyzw[1], xyzw[2])
        return pos, quat
