import numpy as np
import pytest
from conftest import synthetic_clip

from bfm.motion.clip import ClipError, MotionClip, import_mjlab_clip, load_clip
from bfm.motion.export import export_mjlab_clip
from bfm.robot import JOINT_NAMES, JOINT_NAMES_29


def test_round_trip(tmp_path, clip):
    path = clip.save(tmp_path / "c.npz")
    back = load_clip(path)
    assert back.name == clip.name and back.fps == clip.fps
    for key in ("root_pos", "root_quat", "joint_pos", "joint_vel", "root_lin_vel", "root_ang_vel"):
        np.testing.assert_allclose(getattr(back, key), getattr(clip, key), atol=1e-5)


def test_derived_velocities(clip):
    np.testing.assert_allclose(clip.root_lin_vel[5:-5, 0], 0.3, atol=1e-6)
    np.testing.assert_allclose(clip.root_ang_vel[5:-5, 2], 0.2, atol=1e-4)


def test_mjlab_export_import_round_trip(tmp_path, assets, clip):
    path = export_mjlab_clip(clip, tmp_path / "mjlab.npz")
    data = np.load(path)
    assert data["body_pos_w"].shape == (clip.num_frames, 30, 3)
    back = import_mjlab_clip(path, name=clip.name)
    np.testing.assert_allclose(back.root_pos, clip.root_pos, atol=1e-5)
    np.testing.assert_allclose(back.joint_pos, clip.joint_pos, atol=1e-5)


def test_subset_and_reordered_joints(tmp_path, clip):
    names = list(reversed(JOINT_NAMES))  # the 23 controlled joints only, reversed
    order = [JOINT_NAMES_29.index(n) for n in names]
    np.savez(tmp_path / "c.npz", fps=50.0, root_pos=clip.root_pos, root_quat=clip.root_quat,
             joint_pos=clip.joint_pos[:, order], joint_names=np.array(names))
    back = load_clip(tmp_path / "c.npz")
    controlled = [JOINT_NAMES_29.index(n) for n in JOINT_NAMES]
    np.testing.assert_allclose(back.joint_pos[:, controlled], clip.joint_pos[:, controlled], atol=1e-6)


def _write(tmp_path, **overrides):
    c = synthetic_clip()
    fields = dict(fps=50.0, root_pos=c.root_pos, root_quat=c.root_quat, joint_pos=c.joint_pos,
                  joint_names=np.array(JOINT_NAMES_29))
    fields.update(overrides)
    fields = {k: v for k, v in fields.items() if v is not None}
    np.savez(tmp_path / "bad.npz", **fields)
    return tmp_path / "bad.npz"


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(root_pos=np.zeros((101, 2))), "root_pos' must have shape"),
        (dict(joint_pos=np.zeros((50, 29))), "joint_pos' has 50 frames"),
        (dict(fps=0.0), "fps must be a positive"),
        (dict(fps=-5.0), "fps must be a positive"),
        (dict(joint_names=np.array(["knee"] + list(JOINT_NAMES_29[1:]))), "unknown joint names"),
        (dict(root_quat=np.full((101, 4), 2.0)), "not unit length"),
        (dict(joint_pos=None), "missing keys"),
    ],
)
def test_bad_clips_say_what_is_wrong(tmp_path, overrides, message):
    with pytest.raises(ClipError, match=message):
        load_clip(_write(tmp_path, **overrides))


def test_nan_is_located(tmp_path):
    joints = synthetic_clip().joint_pos.copy()
    joints[17, 3] = np.nan
    with pytest.raises(ClipError, match="NaN or infinite value \\(first at frame 17\\)"):
        load_clip(_write(tmp_path, joint_pos=joints))


def test_corrupt_and_missing_files(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ClipError, match="not a readable npz"):
        load_clip(tmp_path / "junk.npz")
    with pytest.raises(ClipError, match="no such file"):
        load_clip(tmp_path / "absent.npz")


def test_missing_controlled_joint(tmp_path, clip):
    names = [n for n in JOINT_NAMES_29 if n != "left_knee_joint"]
    order = [JOINT_NAMES_29.index(n) for n in names]
    with pytest.raises(ClipError, match="controlled joints missing"):
        load_clip(_write(tmp_path, joint_pos=clip.joint_pos[:, order], joint_names=np.array(names)))


def test_too_short():
    c = synthetic_clip()
    with pytest.raises(ClipError, match="at least 2 frames"):
        MotionClip(name="x", fps=50, root_pos=c.root_pos[:1], root_quat=c.root_quat[:1], joint_pos=c.joint_pos[:1])


def _random_clip(seed: int = 0, frames: int = 6) -> MotionClip:
    """Random joint angles inside the G1's limits and a random tilted, turning root."""
    from bfm.kinematics import G1Kinematics
    from bfm.robot import G1  # noqa: F401  (limits come from the model file below)

    rng = np.random.default_rng(seed)
    model = G1Kinematics.from_assets(freeze_wrists=False).model
    names = list(model.names)
    idx = [names.index(j) for j in JOINT_NAMES_29]
    lower = np.array([model.lowerPositionLimit[model.idx_qs[i]] for i in idx])
    upper = np.array([model.upperPositionLimit[model.idx_qs[i]] for i in idx])
    joints = lower + (upper - lower) * rng.uniform(0.1, 0.9, size=(frames, len(JOINT_NAMES_29)))
    quat = rng.normal(size=(frames, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return MotionClip(name="random", fps=50.0, root_pos=rng.normal(size=(frames, 3)), root_quat=quat,
                      joint_pos=joints, source="test")


def test_a_mirrored_clip_moves_the_reflected_body(assets):
    from bfm.kinematics import G1Kinematics
    from bfm.motion.mirror import mirror_clip, mirror_side
    from bfm.robot import BODY_NAMES

    clip = _random_clip()
    mirrored = mirror_clip(clip)
    assert mirrored.name == "random__mirror"
    fk = G1Kinematics.from_assets(freeze_wrists=False)
    pos, quat = fk.body_poses(clip.root_pos, clip.root_quat, clip.joint_pos)
    pos_m, quat_m = fk.body_poses(mirrored.root_pos, mirrored.root_quat, mirrored.joint_pos)
    twin = [BODY_NAMES.index(mirror_side(b)) for b in BODY_NAMES]
    # The MJCF is symmetric to ~10 µm (its link offsets differ in the fifth decimal).
    np.testing.assert_allclose(pos_m, pos[:, twin] * [1, -1, 1], atol=1e-4)
    # Orientations: R -> M R M, i.e. (w, x, y, z) -> (w, -x, y, -z), up to the quaternion's sign.
    expected = quat[:, twin] * [1, -1, 1, -1]
    dots = np.abs((quat_m * expected).sum(-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-5)


def test_mirroring_twice_gives_the_clip_back(assets, clip):
    from bfm.motion.mirror import mirror_clip

    back = mirror_clip(mirror_clip(clip))
    assert back.name == clip.name
    for key in ("root_pos", "root_quat", "joint_pos", "joint_vel", "root_lin_vel", "root_ang_vel"):
        np.testing.assert_allclose(getattr(back, key), getattr(clip, key))
    mirrored = mirror_clip(clip)  # the clip turns left; its mirror turns right at the same rate
    np.testing.assert_allclose(mirrored.root_ang_vel[:, 2], -clip.root_ang_vel[:, 2])


def test_windows_of_a_clip_start_from_its_own_frames():
    clip = synthetic_clip("w", seconds=12.0)
    parts = clip.windows(10.0, 5.0)
    assert [p.name for p in parts] == ["w@0s"]  # 12 s holds one whole 10 s window
    parts = synthetic_clip("w", seconds=25.0).windows(10.0, 5.0)
    assert [p.name for p in parts] == ["w@0s", "w@5s", "w@10s", "w@15s"]
    second = parts[1]
    assert second.duration == pytest.approx(10.0) and second.num_frames == 501
    np.testing.assert_allclose(second.root_pos[0], synthetic_clip("w", seconds=25.0).root_pos[250])
    # the window keeps the clip's velocities (not one-sided differences at its cut)
    np.testing.assert_allclose(second.root_lin_vel[0], synthetic_clip("w", seconds=25.0).root_lin_vel[250])
    assert [p.name for p in synthetic_clip("s", seconds=3.0).windows(10.0, 5.0)] == ["s@0s"]  # shorter: whole
    with pytest.raises(ClipError):
        clip.window(11.99, 1.0)
    with pytest.raises(ClipError):
        clip.windows(10.0, 0.0)


def test_a_retimed_clip_plays_the_same_poses_faster():
    clip = MotionClip("walk", 50.0, np.c_[np.linspace(0, 1, 51), np.zeros((51, 2))],
                      np.tile([1.0, 0, 0, 0], (51, 1)), np.zeros((51, 29)))
    fast = clip.retimed(1.25)
    assert fast.name == "walk@x1.25" and fast.fps == 62.5 and fast.duration == pytest.approx(0.8)
    assert np.array_equal(fast.root_pos, clip.root_pos)
    assert np.allclose(fast.root_lin_vel[:, 0], 1.25 * clip.root_lin_vel[:, 0])
    with pytest.raises(ClipError, match="positive"):
        clip.retimed(0.0)


def test_a_reversed_clip_plays_the_motion_backwards_in_time():
    t = np.linspace(0, 1, 51)[:, None]
    joints = np.tile(np.sin(3 * t), (1, 29))
    clip = MotionClip("walk", 50.0, np.c_[t, np.zeros((51, 1)), np.full_like(t, 0.75)],
                      np.tile([1.0, 0, 0, 0], (51, 1)), joints)
    back = clip.reversed()
    assert back.name == "walk@reversed" and back.fps == clip.fps and back.num_frames == clip.num_frames
    np.testing.assert_allclose(back.root_pos[0], clip.root_pos[-1])  # starts where the walk ended, walks back
    np.testing.assert_allclose(back.root_lin_vel, -clip.root_lin_vel[::-1])
    np.testing.assert_allclose(back.joint_vel, -clip.joint_vel[::-1])
    np.testing.assert_allclose(back.joint_pos, joints[::-1])
    twice = back.reversed()
    for key in ("root_pos", "root_quat", "joint_pos", "root_lin_vel", "root_ang_vel", "joint_vel"):
        np.testing.assert_allclose(getattr(twice, key), getattr(clip, key))


def test_a_strided_clip_takes_shorter_steps_at_the_same_cadence():
    t = np.linspace(0, 1, 51)[:, None]
    joints = np.zeros((51, 29))
    joints[:, :] = 0.2 + 0.3 * np.sin(2 * np.pi * t)  # every joint swings about 0.2
    clip = MotionClip("walk", 50.0, np.c_[1.0 + t, 2.0 + 0.5 * t, np.full_like(t, 0.75)],
                      np.tile([1.0, 0, 0, 0], (51, 1)), joints)
    short = clip.strided(0.5)
    assert short.name == "walk@s0.5" and short.fps == clip.fps and short.num_frames == clip.num_frames
    # the root travels half as far from the same start, at the same height
    np.testing.assert_allclose(short.root_pos[-1], [1.5, 2.25, 0.75], atol=1e-9)
    np.testing.assert_allclose(short.root_lin_vel[:, :2], 0.5 * clip.root_lin_vel[:, :2])
    waist = [i for i, n in enumerate(JOINT_NAMES_29) if n.startswith("waist")]
    legs = [i for i, n in enumerate(JOINT_NAMES_29) if "knee" in n or "hip" in n]
    mean = joints.mean(0)
    np.testing.assert_allclose(short.joint_pos[:, legs] - mean[legs], 0.5 * (joints[:, legs] - mean[legs]), atol=1e-9)
    np.testing.assert_allclose(short.joint_pos[:, waist], joints[:, waist])  # the trunk's lean kept
    np.testing.assert_allclose(short.joint_vel[:, legs], 0.5 * clip.joint_vel[:, legs], atol=1e-9)
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ClipError, match="stride factor"):
            clip.strided(bad)


def test_a_reach_raises_one_arm_to_its_pose_holds_it_and_comes_back():
    from bfm.kinematics import BODY_NAMES, G1Kinematics
    from bfm.motion.clip import REACH_POSES, ClipError, reaching_clip, standing_clip
    from bfm.robot import JOINT_NAMES_29

    clip = reaching_clip("forward", "right", seconds=8.0, reach_s=1.0, hold_s=3.0)
    still = standing_clip(8.0)
    assert clip.name == "reaching@forward_right" and clip.num_frames == still.num_frames
    np.testing.assert_allclose(clip.root_pos, still.root_pos)
    pitch = JOINT_NAMES_29.index("right_shoulder_pitch_joint")
    others = [i for i, n in enumerate(JOINT_NAMES_29) if not n.startswith("right_")]
    np.testing.assert_allclose(clip.joint_pos[:, others], still.joint_pos[:, others])  # one arm only
    np.testing.assert_allclose(clip.joint_pos[:50], still.joint_pos[:50])  # standing for the first second
    np.testing.assert_allclose(clip.joint_pos[100:250, pitch], REACH_POSES["forward"]["shoulder_pitch"])  # held
    np.testing.assert_allclose(clip.joint_pos[-50:], still.joint_pos[-50:])  # and back
    poses, _ = G1Kinematics.from_assets().body_poses(clip.root_pos[[0, 150]], clip.root_quat[[0, 150]],
                                                      clip.joint_pos[[0, 150]])
    hand = BODY_NAMES.index("right_wrist_yaw_link")
    assert poses[1, hand, 2] - poses[0, hand, 2] > 0.4  # the hand 0.44 m higher
    # the left arm's reach is the right one's mirror image
    both = reaching_clip("side", "both")
    left, right = (BODY_NAMES.index(f"{s}_wrist_yaw_link") for s in ("left", "right"))
    poses, _ = G1Kinematics.from_assets().body_poses(both.root_pos[[200]], both.root_quat[[200]],
                                                      both.joint_pos[[200]])
    np.testing.assert_allclose(poses[0, left] * [1, -1, 1], poses[0, right], atol=1e-4)  # the model: to 0.01 mm
    for bad in (("wave", "right"), ("forward", "middle")):
        with pytest.raises(ClipError, match="pose"):
            reaching_clip(*bad)
    with pytest.raises(ClipError, match="does not fit"):
        reaching_clip("forward", "left", seconds=3.0)


def test_a_turn_on_the_spot_turns_its_heading_at_its_rate_from_standing():
    from bfm.motion.clip import ClipError, standing_clip, turning_clip

    clip = turning_clip(-0.5, seconds=4.0, ramp_s=1.0)
    still = standing_clip(4.0)
    assert clip.name == "turning_on_the_spot@-0.5" and clip.num_frames == still.num_frames
    np.testing.assert_allclose(clip.joint_pos, still.joint_pos)
    np.testing.assert_allclose(clip.root_pos, still.root_pos)
    np.testing.assert_allclose(clip.root_ang_vel[:3, 2], 0.0, atol=0.02)  # still at first
    np.testing.assert_allclose(clip.root_ang_vel[75:-5, 2], -0.5, atol=1e-3)  # then the rate
    with pytest.raises(ClipError):
        turning_clip(float("nan"))



def test_style_variants_change_the_arms_and_keep_the_legs_and_root():
    from bfm.motion.styles import restyled, style_variants
    from bfm.robot import G1

    t = np.linspace(0, 1, 51)[:, None]
    joints = np.tile(0.1 * np.sin(3 * t), (1, 29))
    clip = MotionClip("walk", 50.0, np.c_[t, np.zeros((51, 1)), np.full_like(t, 0.75)],
                      np.tile([1.0, 0, 0, 0], (51, 1)), joints)
    first, second = style_variants(clip, 2, seed=3)
    assert (first.name, second.name) == ("walk@style0", "walk@style1")
    again = style_variants(clip, 2, seed=3)[0]  # the same draw on every call: a resumed run has the same takes
    np.testing.assert_array_equal(again.joint_pos, first.joint_pos)
    assert not np.allclose(first.joint_pos, second.joint_pos)
    for variant in (first, second):
        np.testing.assert_array_equal(variant.root_pos, clip.root_pos)
        np.testing.assert_array_equal(variant.root_lin_vel, clip.root_lin_vel)
        moved = ~np.isclose(variant.joint_pos, clip.joint_pos).all(0)
        names = [n for n, m in zip(JOINT_NAMES_29, moved, strict=True) if m]
        assert any("elbow" in n for n in names) and any("shoulder" in n for n in names)
        # the legs' pitch joints, knees, ankles and the frozen wrists keep their angles: the feet their contacts
        assert not any(k in n for n in names for k in ("hip_pitch", "knee", "ankle", "wrist"))
        controlled = variant.joint_pos[:, [JOINT_NAMES_29.index(n) for n in JOINT_NAMES]]
        assert (controlled >= G1.joint_lower - 1e-9).all() and (controlled <= G1.joint_upper + 1e-9).all()
    same = restyled(clip, np.zeros(29), np.ones(29), "walk@style9")
    np.testing.assert_allclose(same.joint_pos, clip.joint_pos)
    np.testing.assert_allclose(same.joint_vel, clip.joint_vel)
    with pytest.raises(ClipError, match="29 joints"):
        restyled(clip, np.zeros(23), np.ones(29), "bad")
    with pytest.raises(ClipError, match="finite"):
        restyled(clip, np.full(29, np.nan), np.ones(29), "bad")
    with pytest.raises(ValueError, match=">= 0"):
        style_variants(clip, -1)
    # with a retime range each variant also plays at its own speed: same poses, frame rate and velocities scaled
    paced = style_variants(clip, 2, seed=3, retime=(0.8, 1.2))
    for variant, plain in zip(paced, (first, second), strict=True):
        factor = variant.fps / clip.fps
        assert 0.8 <= factor <= 1.2 and variant.name == plain.name
        np.testing.assert_allclose(variant.joint_pos, plain.joint_pos)
        np.testing.assert_allclose(variant.joint_vel, plain.joint_vel * factor)
        np.testing.assert_allclose(variant.root_lin_vel, plain.root_lin_vel * factor)
    assert paced[0].fps != paced[1].fps
    for bad in ((1.2, 0.8), (0.0, 1.0), (1.0, float("inf"))):
        with pytest.raises(ValueError, match="retime"):
            style_variants(clip, 1, retime=bad)


def test_bent_legs_keep_the_feet_on_the_floor_and_their_pitch(assets):
    from bfm.kinematics import G1Kinematics
    from bfm.motion.styles import leg_bent, style_variants
    from bfm.robot import BODY_NAMES

    t = np.linspace(0, 1, 51)[:, None]
    joints = np.zeros((51, 29))
    knees = [JOINT_NAMES_29.index(n) for n in ("left_knee_joint", "right_knee_joint")]
    joints[:, knees] = 0.3 + 0.2 * np.sin(6 * t)  # a gait-like knee swing
    clip = MotionClip("walk", 50.0, np.c_[t, np.zeros((51, 1)), np.full_like(t, 0.75)],
                      np.tile([1.0, 0, 0, 0], (51, 1)), joints)
    kinematics = G1Kinematics.from_assets()
    bent = leg_bent(clip, 0.2, "walk@bent", kinematics)
    moved = bent.joint_pos - clip.joint_pos
    for name, share in (("left_knee_joint", 1.0), ("left_hip_pitch_joint", -0.5), ("right_ankle_pitch_joint", -0.5),
                        ("left_shoulder_pitch_joint", 0.0), ("left_hip_roll_joint", 0.0)):
        np.testing.assert_allclose(moved[:, JOINT_NAMES_29.index(name)], 0.2 * share, atol=1e-9)
    feet = [BODY_NAMES.index(f) for f in ("left_ankle_roll_link", "right_ankle_roll_link")]
    before, after = (kinematics.body_poses(c.root_pos, c.root_quat, c.joint_pos)[0][:, feet, 2].min(-1)
                     for c in (clip, bent))
    np.testing.assert_allclose(after, before, atol=1e-9)  # the lower foot where it was: the root came down
    assert (bent.root_pos[:, 2] < clip.root_pos[:, 2] - 0.005).all()
    np.testing.assert_allclose(bent.root_lin_vel[1:-1, 2], np.gradient(bent.root_pos[:, 2], 0.02)[1:-1], atol=1e-6)
    # variants without a bend are those of before; with one, their other draws are the same
    plain = style_variants(clip, 2, seed=3)
    with_bend = style_variants(clip, 2, seed=3, leg_bend=(0.05, 0.15), kinematics=kinematics)
    arms = [i for i, n in enumerate(JOINT_NAMES_29) if "elbow" in n]
    np.testing.assert_allclose(with_bend[0].joint_pos[:, arms], plain[0].joint_pos[:, arms])
    extra = with_bend[0].joint_pos[:, knees[0]] - plain[0].joint_pos[:, knees[0]]
    assert 0.05 <= extra.mean() <= 0.15 and np.ptp(extra) < 1e-9
    with pytest.raises(ValueError, match="leg_bend"):
        style_variants(clip, 1, leg_bend=(0.2, 0.1))
    with pytest.raises(ClipError, match="finite"):
        leg_bent(clip, float("nan"), "bad", kinematics)
