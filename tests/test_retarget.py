"""Retargeting human motion to the G1: kinematics, both stages, the report, the CLI, the held-out set.

Synthetic BVH files are written here; one integration test uses a short slice of a fetched human capture.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from bfm.motion.clip import load_clip
from bfm.retarget import BvhError, LinkMatch, RetargetConfig, SkeletonMap, retarget_bvh
from bfm.retarget.bvh import Bvh, BvhJoint, format_bvh
from bfm.retarget.kinematics import TorchG1Kinematics, foot_sole_points, points_on_bodies
from bfm.retarget.motion import MotionObjective, MotionWeights
from bfm.retarget.shape import fit_shape
from bfm.robot import BODY_NAMES, G1, JOINT_NAMES_29

Y_TO_Z = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
TOE = (0.10, 0.0, -0.035)
NECK = (0.0, 0.0, 0.28)


@pytest.fixture(scope="module")
def fk(assets):
    return TorchG1Kinematics(assets.robot_xml)


# --- kinematics -------------------------------------------------------------------------------------

def test_torch_kinematics_agrees_with_pinocchio(fk, assets):
    from bfm.kinematics import G1Kinematics

    rng = np.random.default_rng(3)
    frames = 20
    root_pos = rng.normal(size=(frames, 3))
    root_rot = Rotation.random(frames, random_state=4)
    joints = rng.uniform(G1.joint_lower.min(), G1.joint_upper.max(), size=(frames, 29)) * 0.5
    ref_pos, ref_quat = G1Kinematics(assets.robot_xml, freeze_wrists=False).body_poses(
        root_pos, root_rot.as_quat(scalar_first=True), joints)
    pos, rot = fk.body_poses(torch.as_tensor(root_pos), torch.as_tensor(root_rot.as_matrix()), torch.as_tensor(joints))
    assert np.abs(pos.numpy() - ref_pos).max() < 1e-6
    ref_rot = Rotation.from_quat(ref_quat.reshape(-1, 4), scalar_first=True).as_matrix().reshape(rot.shape)
    assert np.abs(rot.numpy() - ref_rot).max() < 1e-6


def test_analytic_jacobians_match_autograd(fk):
    """Stage 2's Gauss-Newton Jacobians against torch autograd, on random frames."""
    frames = 3
    rng = np.random.default_rng(0)
    problem = _toy_problem(frames, rng)
    objective = MotionObjective(problem, G1_MIRROR, fk, MotionWeights())
    x = torch.as_tensor(objective.initial() + rng.normal(scale=0.2, size=(frames, 29)))
    _, jac = objective._points(x, objective.init_rot, jacobian=True)
    for t in range(frames):
        auto = torch.autograd.functional.jacobian(
            lambda v, t=t: objective._points(v[None], objective.init_rot[t:t + 1], jacobian=False)[0][0], x[t])
        assert torch.allclose(jac[t], auto, atol=1e-9), float((jac[t] - auto).abs().max())


def _toy_problem(frames, rng):
    from bfm.retarget.motion import MotionProblem

    return MotionProblem(fps=30.0, targets=rng.normal(size=(frames, len(G1_MIRROR.matches), 3)),
                         contacts=np.ones((frames, 2), dtype=bool), init_root_pos=rng.normal(size=(frames, 3)),
                         init_root_rot=Rotation.random(frames, random_state=1).as_matrix(),
                         init_joints=G1.default_joint_pos)


def test_foot_capsules_are_read_from_the_model(assets):
    points, radius = foot_sole_points(str(assets.robot_xml))
    assert points.shape == (2, 14, 3) and radius == pytest.approx(0.01)
    np.testing.assert_allclose(points[..., 2], -0.025)  # the soles are flat in the ankle-roll frame


# --- a BVH built from the G1 itself -----------------------------------------------------------------

def _g1_bones(assets):
    """The G1 body tree as BVH joints: offsets (m) and fixed rotations from the MJCF, hinge axes."""
    import mujoco

    model = mujoco.MjModel.from_xml_path(str(assets.robot_xml))
    bones = []
    for b, name in enumerate(BODY_NAMES, start=1):
        parent = int(model.body_parentid[b]) - 1
        quat = model.body_quat[b]
        jnt = model.body_jntadr[b]
        axis = model.jnt_axis[jnt] if model.jnt_type[jnt] == mujoco.mjtJoint.mjJNT_HINGE else None
        joint = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, jnt) if axis is not None else None
        bones.append((name, parent, model.body_pos[b].copy(), Rotation.from_quat(quat, scalar_first=True), axis, joint))
    return bones


def g1_bvh(assets, root_pos, root_rot, joints29, fps=30.0) -> str:
    """A Y-up, centimetre BVH whose skeleton is the G1's: its bones, proportions and joint frames,
    plus a toe and a neck point (fixed), moving as the given G1 motion."""
    bones = _g1_bones(assets)
    joints, columns = [], []
    for name, parent, offset, fixed, axis, joint in bones:
        if parent < 0:
            joints.append(BvhJoint(name, -1, np.zeros(3), ("Xposition", "Yposition", "Zposition",
                                                        "Zrotation", "Yrotation", "Xrotation")))
            rot = Rotation.from_matrix(Y_TO_Z.T @ root_rot)
            columns.append(np.concatenate([root_pos @ Y_TO_Z * 100, rot.as_euler("ZYX", degrees=True)], 1))
            continue
        joints.append(BvhJoint(name, parent, offset * 100, ("Zrotation", "Yrotation", "Xrotation")))
        q = joints29[:, JOINT_NAMES_29.index(joint)]
        local = fixed * Rotation.from_rotvec(q[:, None] * axis[None])
        columns.append(local.as_euler("ZYX", degrees=True))
    for side in ("left", "right"):
        ankle = BODY_NAMES.index(f"{side}_ankle_roll_link")
        joints.append(BvhJoint(f"{side}_toe", ankle, np.array(TOE) * 100, ("Zrotation", "Yrotation", "Xrotation")))
        columns.append(np.zeros((len(root_pos), 3)))
    joints.append(BvhJoint("neck", BODY_NAMES.index("torso_link"), np.array(NECK) * 100,
                           ("Zrotation", "Yrotation", "Xrotation"), end_site=np.array([0.0, 0.0, 10.0])))
    columns.append(np.zeros((len(root_pos), 3)))
    return format_bvh(Bvh(joints=joints, frame_time=1.0 / fps, motion=np.concatenate(columns, 1), name="g1"),
                      precision=9)


def _mirror_map() -> SkeletonMap:
    matched = ["hip_roll", "knee", "ankle_roll", "shoulder_roll", "elbow", "wrist_yaw"]
    matches = [LinkMatch(f"{s}_{m}_link", f"{s}_{m}_link") for s in ("left", "right") for m in matched]
    matches += [LinkMatch(f"{s}_toe", f"{s}_ankle_roll_link", TOE) for s in ("left", "right")]
    matches.append(LinkMatch("neck", "torso_link", NECK, 0.5))
    # One scale per limb: with a scale per bone, a chain of bones between two matched links could trade
    # length for bend, and the fit would not be unique.
    groups = {
        "legs": tuple(f"{s}_{p}_link" for s in ("left", "right") for p in (
            "hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")),
        "feet": ("left_toe", "right_toe"),
        "torso": ("waist_yaw_link", "waist_roll_link", "torso_link", "neck"),
        "arms": tuple(f"{s}_{p}_link" for s in ("left", "right") for p in (
            "shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")),
    }
    return SkeletonMap(name="g1_mirror", root="pelvis", matches=tuple(matches), scale_groups=groups,
                       left_foot=("left_ankle_roll_link", "left_toe"),
                       right_foot=("right_ankle_roll_link", "right_toe"))


G1_MIRROR = _mirror_map()


def g1_squat_motion(fk, frames=60, fps=30.0):
    """A G1 motion within its limits, feet flat on the floor: squatting, twisting, waving."""
    t = np.arange(frames) / fps
    q = np.zeros((frames, 29))
    depth = 0.45 + 0.3 * np.sin(2 * np.pi * t / 2.0)
    col = JOINT_NAMES_29.index
    for side, sign in (("left", 1.0), ("right", -1.0)):
        q[:, col(f"{side}_hip_pitch_joint")] = -depth
        q[:, col(f"{side}_knee_joint")] = 2 * depth
        q[:, col(f"{side}_ankle_pitch_joint")] = -depth
        q[:, col(f"{side}_shoulder_pitch_joint")] = -0.6 * np.sin(2 * np.pi * t / 1.5) * sign
        q[:, col(f"{side}_shoulder_roll_joint")] = sign * (0.3 + 0.2 * np.sin(2 * np.pi * t))
        q[:, col(f"{side}_elbow_joint")] = 0.9 + 0.4 * np.sin(2 * np.pi * t / 1.2)
    q[:, col("waist_yaw_joint")] = 0.4 * np.sin(2 * np.pi * t / 2.0)
    root_rot = Rotation.from_euler("z", np.full((frames, 1), 0.3)).as_matrix()
    root_pos = np.zeros((frames, 3))
    # The root moves so that the feet stay planted: soles fixed in x, y and touching z = 0.
    points, radius = foot_sole_points(str(fk.mjcf_path))
    feet = [BODY_NAMES.index(f) for f in G1.feet]
    pos, rot = fk.body_poses(torch.as_tensor(root_pos), torch.as_tensor(root_rot), torch.as_tensor(q), bodies=feet)
    sole = points_on_bodies(pos, rot, torch.as_tensor(points)).numpy()
    root_pos[:, :2] = -(sole[..., :2].mean((1, 2)) - sole[0, ..., :2].mean((0, 1)))
    root_pos[:, 2] = -(sole[..., 2] - radius).min((1, 2))
    return root_pos, root_rot, q


@pytest.fixture(scope="module")
def mirror(assets, fk):
    root_pos, root_rot, q = g1_squat_motion(fk)
    return g1_bvh(assets, root_pos, root_rot, q), (root_pos, root_rot, q)


def test_shape_fit_of_a_g1_shaped_skeleton_finds_unit_scales(mirror, fk):
    from bfm.retarget.bvh import parse_bvh
    from bfm.retarget.human import from_bvh

    human = from_bvh(parse_bvh(mirror[0]))
    fit = fit_shape(human, G1_MIRROR, fk)
    assert fit.mean_rest_error < 1e-4
    for group, scale in fit.group_scale.items():
        assert scale == pytest.approx(1.0, abs=2e-3), group
    assert fit.root_scale == pytest.approx(1.0, abs=2e-3)


def test_g1_shaped_bvh_retargets_with_near_zero_error(mirror, fk):
    text, (root_pos, root_rot, q) = mirror
    clip, report = retarget_bvh(text.encode(), RetargetConfig(skeleton=G1_MIRROR, name="g1", recenter=False), fk)
    assert report.rest_error_m < 1e-4
    assert report.mean_link_error_m < 3e-3, report.summary()
    assert report.joint_limit_violations == 0
    assert report.foot_penetration_max_m <= 1e-6
    assert report.foot_skating_mps < 0.01
    # Every body, matched or not, lands where the G1 that made the capture had it.
    ours, _ = fk.body_poses(torch.as_tensor(clip.root_pos),
                            torch.as_tensor(Rotation.from_quat(clip.root_quat, scalar_first=True).as_matrix()),
                            torch.as_tensor(clip.joint_pos))
    truth, _ = fk.body_poses(torch.as_tensor(root_pos), torch.as_tensor(root_rot), torch.as_tensor(q))
    assert (ours - truth).norm(dim=-1).mean() < 5e-3


# --- a synthetic human capture that asks for more than the G1 can do -------------------------------

_LAFAN_LIKE = {  # joint: (parent, offset in cm); zero pose standing, arms down, Y up, facing +Z, left = +X
    "Hips": (None, (0, 0, 0)), "LeftUpLeg": ("Hips", (9, -4, 0)), "LeftLeg": ("LeftUpLeg", (0, -43, 0)),
    "LeftFoot": ("LeftLeg", (0, -42, 0)), "LeftToe": ("LeftFoot", (0, -7, 15)), "Spine": ("Hips", (0, 8, 0)),
    "Spine1": ("Spine", (0, 12, 0)), "Spine2": ("Spine1", (0, 12, 0)), "Neck": ("Spine2", (0, 24, 0)),
    "Head": ("Neck", (0, 10, 0)), "LeftShoulder": ("Spine2", (3, 19, 0)), "LeftArm": ("LeftShoulder", (14, 0, 0)),
    "LeftForeArm": ("LeftArm", (0, -31, 0)), "LeftHand": ("LeftForeArm", (0, -25, 0)),
}


def _wild_angles(joint: str, phase: np.ndarray) -> np.ndarray:
    """(T, 3) Z, Y, X Euler angles (degrees) of a left-side or central joint at gait phase."""
    zero = np.zeros_like(phase)
    table = {
        "LeftUpLeg": (zero, zero, -70 * np.sin(phase)),  # hip flexion
        "LeftLeg": (zero, zero, 80 + 70 * np.sin(phase)),  # knee 10..150 degrees
        "LeftFoot": (zero, zero, 40 * np.sin(phase)),  # ankle past the G1's +30 / -50 degrees
        "Spine1": (zero, 70 * np.sin(phase / 2), 25 * np.sin(phase)),  # twist, and lean past the waist's 30
        "LeftArm": (-80 + 100 * np.sin(phase), zero, 60 * np.sin(phase)),
        "LeftForeArm": (zero, zero, -120 + zero),
    }
    return np.stack(table.get(joint, (zero, zero, zero)), 1)


def lafan_like_bvh(frames=75, fps=30.0) -> str:
    """A LAFAN1-named skeleton with its own proportions, walking fast with exaggerated swings that ask
    for more than the G1's joint limits allow and push the toes through the floor."""
    names = []
    for name in _LAFAN_LIKE:
        names += [name] + (["Right" + name[4:]] if name.startswith("Left") else [])
    t = np.arange(frames) / fps
    phase = 2 * np.pi * 1.2 * t
    joints, columns = [], []
    for name in names:
        right = name.startswith("Right")
        left_name = "Left" + name[5:] if right else name
        parent, (x, y, z) = _LAFAN_LIKE[left_name]
        if parent is None:
            joints.append(BvhJoint(name, -1, np.zeros(3), ("Xposition", "Yposition", "Zposition",
                                                           "Zrotation", "Yrotation", "Xrotation")))
            columns.append(np.stack([0 * t, 92 + 4 * np.sin(2 * phase), 150 * t, 10 * np.sin(phase), 0 * t, 0 * t], 1))
            continue
        if right:
            parent, x = ("Right" + parent[4:] if parent.startswith("Left") else parent), -x
        angles = _wild_angles(left_name, phase + (np.pi if right else 0.0))
        if right:
            angles[:, :2] *= -1  # mirror: rotations about Z and Y change sign across the sagittal plane
        joints.append(BvhJoint(name, names.index(parent), np.array([x, y, z], float),
                               ("Zrotation", "Yrotation", "Xrotation")))
        columns.append(angles)
    return format_bvh(Bvh(joints=joints, frame_time=1.0 / fps, motion=np.concatenate(columns, 1), name="wild"))


def test_synthetic_motion_respects_limits_and_floor(fk):
    clip, report = retarget_bvh(lafan_like_bvh(), RetargetConfig(name="wild"), fk)
    assert report.skeleton == "lafan1"
    controlled = clip.joint_pos.astype(np.float32)[:, G1.controlled_in_29]
    assert report.joint_limit_violations == 0
    assert np.all(controlled >= G1.joint_lower) and np.all(controlled <= G1.joint_upper)
    # Targets beyond the G1's range: some joints end at their limits, none past them.
    at_limit = np.isclose(controlled, G1.joint_lower, atol=1e-4) | np.isclose(controlled, G1.joint_upper, atol=1e-4)
    assert at_limit.any()
    assert report.foot_penetration_max_m <= 1e-6
    assert np.all(clip.joint_pos[:, [JOINT_NAMES_29.index(j) for j in G1.frozen_joints]] == 0)
    assert report.mean_link_error_m < 0.08


def test_unknown_skeleton_is_a_clear_error(fk):
    text = lafan_like_bvh(frames=5).replace("LeftForeArm", "L_Elbow").replace("RightForeArm", "R_Elbow")
    with pytest.raises(BvhError, match="unknown skeleton.*lafan1 \\(missing \\['LeftForeArm'"):
        retarget_bvh(text, RetargetConfig(), fk)
    with pytest.raises(BvhError, match="needs joints \\['LeftForeArm', 'RightForeArm'\\]"):
        retarget_bvh(text, RetargetConfig(skeleton="lafan1"), fk)


def test_json_mapping_table_and_progress_callback(tmp_path, fk):
    import dataclasses

    from bfm.retarget.skeletons import LAFAN1

    table = {"name": "lafan1_json", "root": LAFAN1.root, "matches": [dataclasses.asdict(m) for m in LAFAN1.matches],
             "scale_groups": {g: list(j) for g, j in LAFAN1.scale_groups.items()},
             "left_foot": list(LAFAN1.left_foot), "right_foot": list(LAFAN1.right_foot)}
    path = tmp_path / "map.json"
    path.write_text(json.dumps(table))
    calls = []
    text = lafan_like_bvh(frames=20)
    clip, report = retarget_bvh(text, RetargetConfig(skeleton=str(path)), fk, on_progress=lambda *a: calls.append(a))
    assert report.skeleton == "lafan1_json" and calls[0] == (1, RetargetConfig().iterations)
    assert len(calls) == report.iterations
    reference, _ = retarget_bvh(text, RetargetConfig(), fk)
    np.testing.assert_allclose(clip.joint_pos, reference.joint_pos, atol=1e-9)
    path.write_text(json.dumps({**table, "root": "Spine"}))
    with pytest.raises(ValueError, match="the map's root 'Spine' is not the skeleton's root 'Hips'"):
        retarget_bvh(text, RetargetConfig(skeleton=str(path)), fk)
    del table["root"]
    path.write_text(json.dumps(table))
    with pytest.raises(ValueError, match="missing field root"):
        retarget_bvh(text, RetargetConfig(skeleton=str(path)), fk)


def test_too_short_a_slice_is_refused(fk):
    with pytest.raises(ValueError, match="fewer than 2 frames"):
        retarget_bvh(lafan_like_bvh(frames=5), RetargetConfig(start=4), fk)


# --- the fetched human captures ---------------------------------------------------------------------

def test_fetched_human_capture_slice(assets, fk, tmp_path):
    path = assets.human_bvh_dir / "human_bvhtools_test.bvh"
    clip, report = retarget_bvh(path, RetargetConfig(start=300, stop=390), fk)
    assert clip.num_frames == 90 and clip.fps == 30.0 and report.skeleton == "lafan1"
    assert report.rest_error_m < 0.005
    assert report.mean_link_error_m < 0.03, report.summary()
    assert report.joint_limit_violations == 0
    assert report.foot_penetration_max_m <= 1e-6
    assert report.foot_skating_mps < 0.05
    assert report.jerk_link < 3 * report.target_jerk_link + 10.0
    saved = load_clip(clip.save(tmp_path / "human.npz"))
    np.testing.assert_allclose(saved.joint_pos, clip.joint_pos, atol=1e-6)
    assert json.dumps(report.to_dict())


def test_cli_retargets_and_reports(tmp_path, capsys):
    from bfm.cli import main

    source = tmp_path / "wild.bvh"
    source.write_text(lafan_like_bvh(frames=30))
    out, report = tmp_path / "wild.npz", tmp_path / "wild.json"
    assert main(["retarget", str(source), str(out), "--quiet", "--report", str(report)]) == 0
    printed = capsys.readouterr().out
    assert "joint-limit violations: 0" in printed and "matched-link error" in printed
    assert load_clip(out).num_frames == 30
    assert json.loads(report.read_text())["joint_limit_violations"] == 0
    bad = tmp_path / "bad.bvh"
    bad.write_text(lafan_like_bvh(frames=30)[:-200])
    assert main(["retarget", str(bad), str(tmp_path / "bad.npz"), "--quiet"]) == 1
    assert "frame 29 has" in capsys.readouterr().err


def test_human_set_is_cached_and_versioned(tmp_path, monkeypatch, fk):
    import bfm.assets
    from bfm.retarget import human_set

    source = tmp_path / "human" / "human_synthetic.bvh"
    source.parent.mkdir()
    source.write_text(lafan_like_bvh(frames=20))
    monkeypatch.setattr(bfm.assets, "fetch_human_bvh", lambda **_: [source])
    monkeypatch.setenv("BFM_CACHE_DIR", str(tmp_path))
    paths = human_set.human_clip_paths(kinematics=fk)
    assert paths == [tmp_path / "motions" / "human" / "human_synthetic.npz"]
    assert human_set.is_current(paths[0]) and load_clip(paths[0]).num_frames == 20
    stamp = paths[0].stat().st_mtime_ns
    assert human_set.human_clip_paths(kinematics=fk) == paths and paths[0].stat().st_mtime_ns == stamp  # cached
    monkeypatch.setattr(human_set, "RETARGET_VERSION", human_set.RETARGET_VERSION + 1)
    assert not human_set.is_current(paths[0])


def test_banded_storage_matches_the_dense_matrix():
    from bfm.retarget.motion import _BAND, NV, _banded

    rng = np.random.default_rng(1)
    frames = 5
    diag = rng.normal(size=(frames, NV, NV))
    diag = diag + diag.transpose(0, 2, 1)
    off1, off2 = rng.normal(size=(frames - 1, NV, NV)), rng.normal(size=(frames - 2, NV))
    dense = np.zeros((frames * NV, frames * NV))
    for t in range(frames):
        dense[t * NV:(t + 1) * NV, t * NV:(t + 1) * NV] = diag[t]
    for t in range(frames - 1):
        dense[t * NV:(t + 1) * NV, (t + 1) * NV:(t + 2) * NV] = off1[t]
    for t in range(frames - 2):
        dense[t * NV:(t + 1) * NV, (t + 2) * NV:(t + 3) * NV] = np.diag(off2[t])
    ab = _banded(diag, off1, off2)
    i, j = np.triu_indices(frames * NV)
    near = j - i <= _BAND
    np.testing.assert_array_equal(ab[_BAND + i[near] - j[near], j[near]], dense[i[near], j[near]])
    assert np.all(dense[i[~near], j[~near]] == 0) and ab.flags["F_CONTIGUOUS"]


def test_floor_lift_envelope_is_smooth_and_never_below_the_need():
    from bfm.retarget.pipeline import smooth_envelope

    need = np.zeros(40)
    need[[10, 11, 25]] = [0.004, 0.002, 0.007]
    lift = smooth_envelope(need, 3)
    assert np.all(lift >= need) and lift.max() == pytest.approx(0.007)
    assert np.abs(np.diff(lift)).max() < 0.0011  # ramps over the window instead of stepping
