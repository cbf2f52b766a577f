"""A clip as BVH on the G1's own skeleton, for Blender and other animation tools, and back.

The skeleton is the G1's body tree (pelvis and its 29 links, named as in the MJCF), each link's OFFSET
its origin in its parent's frame, in metres. The pelvis has position and rotation channels; every link
three rotation channels (Z Y X), holding its fixed mounting rotation times its hinge's rotation, so no
angle is lost in the Euler form. Axes are Y up with the robot facing -Z, as Blender's BVH importer
expects by default (forward -Z, up Y; scale 1 is metres). ``clip_from_bvh`` inverts it exactly.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from bfm.motion.clip import MotionClip
from bfm.retarget.bvh import Bvh, BvhJoint

# G1 coordinates (x forward, y left, z up) -> BVH coordinates (X the robot's right, Y up, Z backwards).
TO_BVH = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
LINK_CHANNELS = ("Zrotation", "Yrotation", "Xrotation")


@functools.lru_cache(maxsize=1)
def _skeleton():
    """Names, parents, offsets (G1 frame), mounting rotations and hinge axes of the 29-joint G1."""
    from bfm.assets import require_assets

    model = mujoco.MjModel.from_xml_path(str(require_assets().robot_xml))
    bodies = range(1, model.nbody)  # pelvis first; parents precede children in an MJCF
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies]
    parents = [int(model.body_parentid[b]) - 1 for b in bodies]
    mounts = [Rotation.from_quat(model.body_quat[b], scalar_first=True).as_matrix() for b in bodies]
    axes = [model.jnt_axis[model.body_jntadr[b]] for b in bodies]  # the pelvis's is its free joint's, unused
    return names, parents, model.body_pos[1:].copy(), np.array(mounts), np.array(axes)


def _hinge(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(angle[:, None] * axis[None]).as_matrix()


def clip_to_bvh(clip: MotionClip) -> Bvh:
    """The clip on the G1's skeleton (all 29 joints; the wrists as the clip has them)."""
    names, parents, offsets, mounts, axes = _skeleton()
    frames = clip.num_frames
    root = TO_BVH @ Rotation.from_quat(clip.root_quat, scalar_first=True).as_matrix() @ TO_BVH.T
    columns = [clip.root_pos @ TO_BVH.T, Rotation.from_matrix(root).as_euler("ZYX", degrees=True)]
    for b in range(1, len(names)):
        local = mounts[b] @ _hinge(axes[b], clip.joint_pos[:, b - 1])  # body b carries hinge b - 1
        columns.append(Rotation.from_matrix(TO_BVH @ local @ TO_BVH.T).as_euler("ZYX", degrees=True))
    joints = [BvhJoint(name, parent, TO_BVH @ offset, ROOT_CHANNELS if parent < 0 else LINK_CHANNELS)
              for name, parent, offset in zip(names, parents, offsets, strict=True)]
    return Bvh(joints, 1.0 / clip.fps, np.concatenate(columns, axis=1).reshape(frames, -1), clip.name)


def clip_from_bvh(bvh: Bvh) -> MotionClip:
    """A BVH written by ``clip_to_bvh`` back to a clip: root pose and the 29 joint angles."""
    names, _, _, mounts, axes = _skeleton()
    if bvh.names != names:
        raise ValueError("not a BVH on the G1's skeleton (its joints are not the G1's links)")
    rotations, translations = bvh.local_transforms()
    back = np.einsum("ij,tbjk,kl->tbil", TO_BVH.T, rotations, TO_BVH)  # into G1 coordinates
    root_quat = Rotation.from_matrix(back[:, 0]).as_quat(scalar_first=True)
    joints = np.zeros((bvh.num_frames, len(names) - 1))
    for b in range(1, len(names)):
        hinge = np.einsum("ji,tjk->tik", mounts[b], back[:, b])  # mount^T @ local
        joints[:, b - 1] = Rotation.from_matrix(hinge).as_rotvec() @ axes[b]
    return MotionClip(name=bvh.name, fps=bvh.fps, root_pos=translations[:, 0] @ TO_BVH, root_quat=root_quat,
                      joint_pos=joints)
