import mujoco
import numpy as np

from bfm.robot import BODY_NAMES, FROZEN_JOINTS, G1, JOINT_NAMES, JOINT_NAMES_29
from bfm.sim.model import PhysicsConfig, build_model


def test_description_matches_fetched_mjcf(assets):
    full = mujoco.MjModel.from_xml_path(str(assets.scene_xml))
    assert [full.joint(i).name for i in range(1, full.njnt)] == list(JOINT_NAMES_29)
    assert [full.body(i).name for i in range(1, full.nbody)] == list(BODY_NAMES)
    for j, name in enumerate(G1.joint_names):
        joint = full.joint(name)
        np.testing.assert_allclose(joint.range, [G1.joint_lower[j], G1.joint_upper[j]], atol=1e-6)
        act = full.actuator(name)
        np.testing.assert_allclose(act.gainprm[0], G1.kp[j], rtol=1e-9)
        np.testing.assert_allclose(-act.biasprm[2], G1.kd[j], rtol=1e-9)
        np.testing.assert_allclose(act.forcerange, [-G1.torque_limit[j], G1.torque_limit[j]])


def test_wrists_frozen_gives_23_controlled_dof(assets):
    model = build_model(PhysicsConfig())
    assert len(JOINT_NAMES) == 23 and len(FROZEN_JOINTS) == 6
    assert (model.nq, model.nv, model.nu) == (30, 29, 23)
    assert [model.actuator(i).name for i in range(model.nu)] == list(JOINT_NAMES)
    # The wrist links still exist, welded to the forearm.
    assert model.body("left_wrist_yaw_link").id > 0


def test_keypoint_and_vr_bodies_are_tracked():
    for body in (*G1.feet, *G1.selected_keypoints, *G1.vr_bodies):
        assert body in G1.tracked_bodies
    assert G1.tracked_bodies[0] == "pelvis"
    assert len(G1.vr_bodies) == 3
    assert np.all(G1.default_joint_pos >= G1.joint_lower) and np.all(G1.default_joint_pos <= G1.joint_upper)
