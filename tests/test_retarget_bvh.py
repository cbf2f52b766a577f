"""The BVH reader: conventions, units and up axis, and clear errors for bad files. No assets needed."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from bfm.retarget.bvh import Bvh, BvhError, BvhJoint, format_bvh, forward_kinematics, parse_bvh
from bfm.retarget.human import from_bvh, guess_units

SMALL = """HIERARCHY
ROOT Hips
{
  OFFSET 0 90 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Chest
  {
    OFFSET 0 50 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    End Site
    {
      OFFSET 0 20 0
    }
  }
  JOINT Leg
  {
    OFFSET 10 -5 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    JOINT Foot
    {
      OFFSET 0 -80 0
      CHANNELS 3 Zrotation Yrotation Xrotation
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.033333
0 90 0 0 0 0 0 0 0 0 0 0 0 0 0
10 90 0 90 0 0 0 0 0 0 0 0 0 0 0
"""


def test_parse_small_file():
    bvh = parse_bvh(SMALL, name="small")
    assert bvh.names == ["Hips", "Chest", "Leg", "Foot"]
    assert list(bvh.parents) == [-1, 0, 0, 2]
    assert bvh.num_frames == 2 and bvh.fps == 30.0  # 0.033333 is a rounded 1/30
    assert bvh.joints[1].end_site is not None and bvh.joints[3].end_site is None
    np.testing.assert_allclose(bvh.offsets[3], [0, -80, 0])


def test_euler_order_and_forward_kinematics():
    bvh = parse_bvh(SMALL)
    rot, trans = bvh.local_transforms()
    pos, _ = forward_kinematics(bvh.parents, rot, trans)
    np.testing.assert_allclose(pos[0, 1], [0, 140, 0], atol=1e-9)
    # Frame 1: the root turns 90 degrees about Z, so the chest (up, +Y) swings to -X from the root.
    np.testing.assert_allclose(pos[1, 0], [10, 90, 0], atol=1e-9)
    np.testing.assert_allclose(pos[1, 1] - pos[1, 0], [-50, 0, 0], atol=1e-9)


def test_composed_euler_matches_channel_order():
    """'Zrotation Xrotation' composes as Rz @ Rx (intrinsic, in the order listed)."""
    from scipy.spatial.transform import Rotation

    joints = [BvhJoint("root", -1, np.zeros(3), ("Zrotation", "Xrotation")),
              BvhJoint("tip", 0, np.array([0.0, 1.0, 0.0]), ())]
    bvh = Bvh(joints=joints, frame_time=0.1, motion=np.array([[30.0, 70.0]]))
    rot, trans = bvh.local_transforms()
    pos, _ = forward_kinematics(bvh.parents, rot, trans)
    expected = Rotation.from_euler("ZX", [30.0, 70.0], degrees=True).apply([0.0, 1.0, 0.0])
    np.testing.assert_allclose(pos[0, 1], expected, atol=1e-12)


def test_format_round_trip_and_bytes_and_path(tmp_path):
    bvh = parse_bvh(SMALL)
    again = parse_bvh(format_bvh(bvh).encode())
    assert again.names == bvh.names
    np.testing.assert_allclose(again.motion, bvh.motion)
    path = tmp_path / "walk.bvh"
    path.write_text(SMALL)
    assert parse_bvh(path).name == "walk" and parse_bvh(str(path)).num_frames == 2


def test_units_and_up_axis_are_handled():
    from scipy.spatial.transform import Rotation

    cm = parse_bvh(SMALL)
    assert guess_units(cm) == "cm"
    pos = from_bvh(cm).positions()
    # Y up in centimetres becomes z up in metres; +Z (the character's front) becomes +x.
    np.testing.assert_allclose(pos[0, 1], [0, 0, 1.4], atol=1e-9)
    np.testing.assert_allclose(pos[1, 0], [0, 0.1, 0.9], atol=1e-9)
    # The same capture written in metres with z up: root position and rotation turned by the Y-to-z
    # rotation, every offset in metres. It must give the same world motion.
    y_to_z = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    motion = cm.motion.copy()
    motion[:, :3] = cm.motion[:, :3] / 100 @ y_to_z.T
    root_y = Rotation.from_euler("ZYX", cm.motion[:, 3:6], degrees=True).as_matrix()
    with warnings.catch_warnings():  # the turn is a gimbal-locked Euler triple; still exact as a matrix
        warnings.simplefilter("ignore", UserWarning)
        motion[:, 3:6] = Rotation.from_matrix(y_to_z @ root_y).as_euler("ZYX", degrees=True)
    joints = [BvhJoint(j.name, j.parent, j.offset / 100, j.channels,
                       None if j.end_site is None else j.end_site / 100) for j in cm.joints]
    metres = Bvh(joints=joints, frame_time=cm.frame_time, motion=motion)
    assert guess_units(metres) == "m"
    np.testing.assert_allclose(from_bvh(metres, up="z").positions(), pos, atol=1e-9)


def test_unguessable_units_are_refused():
    tiny = SMALL.replace("OFFSET 0 -80 0", "OFFSET 0 -0.0008 0").replace("OFFSET 0 50 0", "OFFSET 0 0.0005 0")
    tiny = tiny.replace("OFFSET 10 -5 0", "OFFSET 0.0001 0 0").replace("OFFSET 0 20 0", "OFFSET 0 0.0002 0")
    with pytest.raises(BvhError, match="cannot guess its units"):
        from_bvh(parse_bvh(tiny))
    assert from_bvh(parse_bvh(tiny), units="m").num_frames == 2


@pytest.mark.parametrize("text, message", [
    (SMALL[: SMALL.index("MOTION")], "file ends early"),
    (SMALL[: SMALL.index("JOINT Leg")], "file ends early"),
    (SMALL.rsplit("\n", 2)[0] + "\n", "truncated: the header declares 2 frames but 1 frame lines follow"),
    (SMALL.replace("10 90 0 90 0 0 0 0 0 0 0 0 0 0 0", "10 90 0 90 0 0 0 0 0 0 0 0 0 0"),
     "frame 1 has 14 values but the hierarchy declares 15 channels"),
    (SMALL.replace("CHANNELS 3 Zrotation Yrotation Xrotation\n    End", "CHANNELS 3 Zrotation Yrotation\n    End"),
     "declares 3 channels but names 2"),
    (SMALL.replace("CHANNELS 3 Zrotation Yrotation Xrotation\n    JOINT Foot",
                   "CHANNELS 3 Zrotation Yrotation Wrotation\n    JOINT Foot"), "unknown or repeated channels"),
    (SMALL.replace("10 90 0 90", "10 90 0 nine"), "not a number"),
    (SMALL.replace("Frame Time: 0.033333", "Frame Time: 0"), "frame time must be positive"),
    (SMALL.replace("Frames: 2", "Frames: two"), "frame count is not an integer"),
    (SMALL.replace("HIERARCHY", "HIERARCHIE"), "starts with HIERARCHY"),
    (SMALL.replace("JOINT Foot", "JOINT Leg"), "used twice"),
    (SMALL.replace("OFFSET 0 -80 0", "OFFSET 0 -80"), "OFFSET needs 3 numbers"),
    (SMALL + "1 2 3\n", "more frame lines than"),
])
def test_bad_files_give_clear_errors(text, message):
    with pytest.raises(BvhError, match=message):
        parse_bvh(text, name="bad")


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(BvhError, match="no such file"):
        parse_bvh(tmp_path / "none.bvh")
