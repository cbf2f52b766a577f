import mujoco
import numpy as np
import pytest

from bfm.kinematics import G1Kinematics
from bfm.motion.clip import load_clip
from bfm.robot import BODY_NAMES, G1
from bfm.sim.model import PhysicsConfig, build_model


@pytest.fixture(scope="module")
def real_frames(assets):
    clip = load_clip(assets.motion_dir / "walk_sideway_left_loop_002__A021.npz")
    rows = np.linspace(0, clip.num_frames - 1, 12).astype(int)
    return clip, rows


def test_pinocchio_matches_mujoco_29dof_on_clip_frames(assets, real_frames):
    clip, rows = real_frames
    model = mujoco.MjModel.from_xml_path(str(assets.scene_xml))
    data = mujoco.MjData(model)
    kin = G1Kinematics(assets.robot_xml, freeze_wrists=False)
    pos, quat = kin.body_poses(clip.root_pos[rows], clip.root_quat[rows], clip.joint_pos[rows])
    for k, t in enumerate(rows):
        data.qpos[:] = np.concatenate([clip.root_pos[t], clip.root_quat[t], clip.joint_pos[t]])
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(pos[k], data.xpos[1:], atol=1e-6)
        dots = np.abs(np.sum(quat[k] * data.xquat[1:], axis=1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-6)


def test_frozen_wrist_kinematics_match_the_simulated_robot(assets, real_frames):
    clip, rows = real_frames
    model = build_model(PhysicsConfig())
    data = mujoco.MjData(model)
    kin = G1Kinematics(assets.robot_xml, freeze_wrists=True)
    pos, _ = kin.body_poses(clip.root_pos[rows], clip.root_quat[rows], clip.joint_pos[rows])
    for k, t in enumerate(rows):
        data.qpos[:] = np.concatenate([clip.root_pos[t], clip.root_quat[t], clip.joint_pos[t, G1.controlled_in_29]])
        mujoco.mj_kinematics(model, data)
        for b, name in enumerate(BODY_NAMES):
            np.testing.assert_allclose(pos[k, b], data.body(name).xpos, atol=1e-6)


def test_fetched_clip_bodies_reproduced(assets):
    raw = np.load(assets.raw_motion_dir / "WalkandRun" / "walk_forward_loop_002__A022.npz")
    clip = load_clip(assets.motion_dir / "walk_forward_loop_002__A022.npz")
    kin = G1Kinematics(assets.robot_xml, freeze_wrists=False)
    pos, _ = kin.body_poses(clip.root_pos[:20], clip.root_quat[:20], clip.joint_pos[:20])
    np.testing.assert_allclose(pos, raw["body_pos_w"][:20], atol=1e-5)
