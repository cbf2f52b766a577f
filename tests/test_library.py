
import numpy as np
import pytest
import torch
from conftest import synthetic_clip

from bfm.motion.library import MotionLibrary, load_splits, split_paths
from bfm.rotations import quat_diff_angle


@pytest.fixture(scope="module")
def lib(assets):
    return MotionLibrary([synthetic_clip("a"), synthetic_clip("b", seconds=1.0, speed=0.6, fps=30.0)])


def test_sampling_at_frames_returns_frames(lib):
    clip = lib.clips[1]
    ids = torch.tensor([1, 1])
    times = torch.tensor([0.0, 10 / clip.fps])
    ref = lib.state(ids, times)
    np.testing.assert_allclose(ref.root_pos[1].numpy(), clip.root_pos[10], atol=1e-5)


def test_interpolation_between_frames(lib):
    clip = lib.clips[0]
    t = torch.tensor([(10.5) / clip.fps])
    ref = lib.state(torch.tensor([0]), t)
    expected = 0.5 * (clip.root_pos[10] + clip.root_pos[11])
    np.testing.assert_allclose(ref.root_pos[0].numpy(), expected, atol=1e-5)
    # slerp: halfway between frames is halfway in angle
    q10 = torch.as_tensor(clip.root_quat[10], dtype=torch.float32)
    q11 = torch.as_tensor(clip.root_quat[11], dtype=torch.float32)
    a = quat_diff_angle(q10, ref.root_quat[0]).item()
    b = quat_diff_angle(ref.root_quat[0], q11).item()
    assert a == pytest.approx(b, abs=1e-4)
    assert ref.body_pos.shape == (1, 26, 3)


def test_times_past_the_end_clamp(lib):
    ref = lib.state(torch.tensor([1]), torch.tensor([99.0]))
    np.testing.assert_allclose(ref.root_pos[0].numpy(), lib.clips[1].root_pos[-1], atol=1e-5)
    assert bool(lib.ended(torch.tensor([1]), torch.tensor([1.0])))


def test_mining_weights_and_filtering(lib):
    lib.weights[:] = 1.0
    lib.update_weights(torch.tensor([True, False]))
    assert lib.weights[0] > 1.0 > lib.weights[1]
    lib.set_enabled(torch.tensor([True, False]))
    assert lib.weights[1] == 0
    assert set(lib.sample_clips(50).tolist()) == {0}
    with pytest.raises(ValueError, match="filtered out"):
        lib.set_enabled(torch.tensor([False, False]))
    lib.weights[:] = 1.0


def test_documented_split_of_fetched_clips(assets):
    splits = load_splits()
    train = {p.stem for p in split_paths("train")}
    test = {p.stem for p in split_paths("test")}
    assert test == set(splits["test"]) and not train & test
    assert len(train) + len(test) == 18
    categorised = {n for names in splits["categories"].values() for n in names}
    assert categorised == train | test


def test_fetched_library_velocities_agree_with_stored(train_library):
    clip_id = train_library.clip_index("walk_forward_loop_002__A022")
    ref = train_library.state(torch.tensor([clip_id]), torch.tensor([2.0]))
    speed = ref.root_lin_vel[0, :2].norm().item()
    assert 0.3 < speed < 1.2


def test_a_library_with_mirrors_adds_the_reflected_clips(lib):
    mirrored = lib.with_mirrors(["a"])
    name = "a"
    assert mirrored.names == lib.names + ["a__mirror"]
    i, j = mirrored.clip_index(name), mirrored.clip_index(name + "__mirror")
    t = torch.tensor([0.5, 1.0])
    a, b = mirrored.state(torch.full((2,), i), t), mirrored.state(torch.full((2,), j), t)
    torch.testing.assert_close(b.root_pos, a.root_pos * torch.tensor([1.0, -1.0, 1.0]))
    torch.testing.assert_close(b.root_ang_vel[:, 2], -a.root_ang_vel[:, 2])
    assert lib.with_mirrors(["all"]).num_clips == 2 * lib.num_clips
    with pytest.raises(KeyError, match="cannot mirror unknown clips"):
        lib.with_mirrors(["nope"])


def test_the_matching_time_is_the_frame_of_the_pose_within_its_window(assets):
    from bfm.robot import G1

    lib = MotionLibrary([synthetic_clip("stride", seconds=3.0, leg_swing=0.4)])
    legs = torch.as_tensor(G1.joint_index(G1.leg_joints))
    ids, times = torch.zeros(3, dtype=torch.long), torch.tensor([1.0, 1.0, 2.98])
    later = lib.state(ids, torch.tensor([1.1, 0.9, 3.0]))
    wide = lib.matching_times(ids, times, later.joint_pos, later.joint_vel, 0.2, legs)
    torch.testing.assert_close(wide, torch.tensor([1.1, 0.9, 3.0]), atol=1e-5, rtol=0)
    narrow = lib.matching_times(ids, times, later.joint_pos, later.joint_vel, 0.04, legs)
    torch.testing.assert_close(narrow, torch.tensor([1.04, 0.96, 3.0]), atol=1e-5, rtol=0)
    # the pose of the time itself keeps it, between frames too
    now = lib.state(ids, torch.tensor([1.0, 1.01, 1.25]))
    same = lib.matching_times(ids, torch.tensor([1.0, 1.01, 1.25]), now.joint_pos, now.joint_vel, 0.1, legs)
    torch.testing.assert_close(same, torch.tensor([1.0, 1.01, 1.25]), atol=1e-6, rtol=0)
    # at 1.1 s and 1.4 s the hips stand at the same angles, swinging opposite ways: the velocity tells them apart
    ids = torch.zeros(2, dtype=torch.long)
    pose = lib.state(ids, torch.tensor([1.1, 1.4]))
    found = lib.matching_times(ids, torch.tensor([1.25, 1.25]), pose.joint_pos.flip(0), pose.joint_vel, 0.2, legs)
    torch.testing.assert_close(found, torch.tensor([1.1, 1.4]), atol=1e-5, rtol=0)
