import numpy as np
import pytest
import torch

from bfm.interface import INTERFACE, MaskError


def test_sizes_come_from_one_definition():
    assert INTERFACE.num_elements == 12 + 25 + 23
    assert INTERFACE.goal_dim == 12 + 25 * 3 + 23
    assert INTERFACE.segment("keypoints") == slice(12, 12 + 75)
    assert INTERFACE.segment("joints").stop == INTERFACE.goal_dim


def test_mask_by_name():
    m = INTERFACE.select(["root.lin_vel.xy", "root.ang_vel.z", "keypoints.left_hand"])
    assert INTERFACE.names_of(m) == ["root.lin_vel.x", "root.lin_vel.y", "root.ang_vel.z", "keypoints.left_hand"]
    assert INTERFACE.select(["root"]).sum() == 12
    assert INTERFACE.select(["joints"]).sum() == 23
    dims = INTERFACE.expand(torch.as_tensor(INTERFACE.select(["keypoints.left_hand"])))
    assert dims.sum() == 3
    start = INTERFACE._by_name["keypoints.left_hand"].start
    assert dims[start:start + 3].all()


def test_bad_names_and_masks():
    with pytest.raises(MaskError, match="not an element or group"):
        INTERFACE.select(["root.teleport"])
    with pytest.raises(MaskError, match="must have shape"):
        INTERFACE.check_mask(np.ones(7))
    with pytest.raises(MaskError, match="0 or 1"):
        INTERFACE.check_mask(np.full(INTERFACE.num_elements, 0.5))
    with pytest.raises(MaskError, match="does not match"):
        INTERFACE.check_mask(np.ones((3, INTERFACE.num_elements)), num_envs=4)


def test_bernoulli_mask_rate():
    masks = INTERFACE.sample_masks(2000, 0.5, torch.Generator().manual_seed(0))
    assert abs(masks.float().mean().item() - 0.5) < 0.01
    assert INTERFACE.sample_masks(10, 1.0).all()


def test_goal_of_robot_on_reference(train_library):
    ref = train_library.state(torch.tensor([0, 3]), torch.tensor([1.0, 2.0]))
    goal = INTERFACE.goal_from_reference(ref, ref.root_pos, ref.root_quat)
    root = goal[:, INTERFACE.segment("root")]
    assert torch.allclose(root[:, :2], torch.zeros(2, 2), atol=1e-5)  # no translation error
    assert torch.allclose(root[:, 5], torch.zeros(2), atol=1e-5)  # no heading error
    assert torch.allclose(root[:, 2], ref.root_pos[:, 2])
    torch.testing.assert_close(goal[:, INTERFACE.segment("joints")], ref.joint_pos)
    masked = INTERFACE.masked(goal, torch.as_tensor(INTERFACE.select(["joints"])))
    assert torch.all(masked[:, :INTERFACE.segment("joints").start] == 0)
    hand = INTERFACE._by_name["keypoints.left_hand"].slice
    assert 0.1 < goal[0, hand].norm() < 0.8
