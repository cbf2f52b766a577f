"""The 3D view's logic without a browser: the follow camera keeps a walking robot in the middle of the
view, left of the panel, and moves smoothly; the status panel keeps its three lines; gizmos sit apart."""

from __future__ import annotations

import numpy as np
import pytest

from studio.view import GIZMO_SCALE, follow_step, status_lines


def _screen(position, look_at, point, fov_y: float, aspect: float) -> np.ndarray:
    """Normalised screen coordinates (-1..1) of a point seen by a pinhole camera with z up."""
    forward = look_at - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = point - position
    depth = rel @ forward
    half_h = np.tan(fov_y / 2)
    return np.array([(rel @ right) / depth / (half_h * aspect), (rel @ up) / depth / half_h])


def test_the_follow_camera_keeps_a_walking_robot_in_the_middle_half():
    dt, fov, aspect = 1.0 / 25.0, np.radians(50.0), 16 / 9
    position, look_at = np.array([1.9, 1.3, 1.25]), np.array([0.0, 0.0, 0.75])
    steps, robot, heading = [], np.array([0.0, 0.0, 0.78]), 0.0
    for k in range(int(20.0 / dt)):  # 20 s at 1 m/s: a gentle arc, then a tight turn
        t = k * dt
        heading += (0.1 if t < 12 else 0.8) * dt
        robot = robot + np.array([np.cos(heading), np.sin(heading), 0.0]) * dt
        new_position, look_at = follow_step(position, look_at, robot, dt)
        steps.append(np.linalg.norm(new_position - position))
        position = new_position
        if t > 1.0:
            x, y = _screen(position, look_at, robot, fov, aspect)
            assert abs(x) < 0.5 and abs(y) < 0.5, (t, x, y)  # the middle half of the view
    jerk = np.abs(np.diff(steps))
    assert jerk.max() < 0.02  # metres per frame: eased, no jumps
    for _ in range(100):  # standing still: the camera settles with the robot left of the middle
        position, look_at = follow_step(position, look_at, robot, dt)
    assert -0.4 < _screen(position, look_at, robot, fov, aspect)[0] < -0.05


def test_a_reset_far_away_is_caught_up_at_once():
    position, look_at = np.array([2.0, 0.0, 1.2]), np.array([0.0, 0.0, 0.75])
    _, after = follow_step(position, look_at, np.array([10.0, 0.0, 0.78]), 0.04)
    assert after[0] == pytest.approx(10.0, abs=0.5)


def _snapshot(**overrides) -> dict:
    snap = {"notice": "", "policy": {"label": "bfm: bfm.pt"}, "on_clip": True, "clip": "walk", "time": 1.234,
            "paused": False, "mode_label": "tracking", "falls": 2,
            "last_event": {"kind": "fall", "message": "the robot fell " + "very " * 40 + "far <b>"}}
    return {**snap, **overrides}


def test_the_status_keeps_three_lines_and_names_the_composition():
    lines = status_lines(_snapshot())
    assert len(lines) == 3 and "&lt;b&gt;" in lines[2]  # escaped, cut by the panel, never a fourth line
    composing = status_lines(_snapshot(mode_label="compose vr → locomotion (α 0.50)", on_clip=False))
    assert "compose vr → locomotion" in composing[1] and "no clip underneath" in composing[1]
    assert len(status_lines(_snapshot(last_event=None, notice="no checkpoint loaded"))) == 3


def test_vr_targets_start_apart_at_head_and_hands(assets):
    from studio.session import Session, SessionConfig, load_library
    from studio.testing import TEST_CLIPS

    session = Session(SessionConfig(), library=load_library(TEST_CLIPS[:1]))
    session.set_mode("vr")
    targets = session.controls.vr_targets
    distances = [np.linalg.norm(targets[a] - targets[b]) for a, b in ((0, 1), (0, 2), (1, 2))]
    assert min(distances) > 2 * GIZMO_SCALE
    assert targets[0, 2] > 1.1  # the head, not the torso link at the waist
