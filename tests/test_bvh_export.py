"""BVH on the G1's skeleton: read back with the project's own BVH reader, it gives the clip's joint angles
and root pose, and its forward kinematics puts every link where MuJoCo does (in Y-up axes)."""

from __future__ import annotations

import mujoco
import numpy as np

from bfm.motion.bvh_export import TO_BVH, clip_from_bvh, clip_to_bvh
from bfm.motion.clip import load_clip
from bfm.retarget.bvh import format_bvh, forward_kinematics, parse_bvh


def test_bvh_round_trip_and_link_positions(assets):
    from bfm.motion.library import split_paths

    clip = load_clip(next(p for p in split_paths("all") if p.stem.startswith("walk_forward")))
    clip = clip.slice(0, 120)
    clip.joint_pos[:, -3:] = 0.3  # a wrist that moves, so all 29 hinges are checked
    text = format_bvh(clip_to_bvh(clip))
    bvh = parse_bvh(text, name=clip.name)
    assert bvh.fps == clip.fps and len(bvh.joints) == 30 and bvh.joints[0].name == "pelvis"
    back = clip_from_bvh(bvh)
    assert np.abs(back.joint_pos - clip.joint_pos).max() < 1e-6
    assert np.abs(back.root_pos - clip.root_pos).max() < 1e-5
    assert np.abs(np.abs((back.root_quat * clip.root_quat).sum(1)) - 1.0).max() < 1e-9
    positions, _ = forward_kinematics(bvh.parents, *bvh.local_transforms())
    model = mujoco.MjModel.from_xml_path(str(assets.robot_xml))
    data = mujoco.MjData(model)
    for t in (0, 60, 119):
        data.qpos[:3], data.qpos[3:7], data.qpos[7:] = clip.root_pos[t], clip.root_quat[t], clip.joint_pos[t]
        mujoco.mj_kinematics(model, data)
        assert np.abs(positions[t] - data.xpos[1:] @ TO_BVH.T).max() < 1e-5
    assert positions[0, 0, 1] > 0.5  # Y is up: the pelvis stands above the floor
