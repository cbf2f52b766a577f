"""The 3D view's logic without a browser: the follow camera keeps a walking robot in the middle of the
view, left of the panel, and moves smoothly; the status panel keeps its three lines; gizmos sit apart."""

from __future__ import annotations

import numpy as np
import pytest

from studio.view import FOLLOW_TAU_S, GIZMO_SCALE, follow_step, status_lines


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


def _walk(dt: float, seconds: float, position, look_at, fov: float, aspect: float, resets: bool = False):
    """A robot walking at 1 m/s (a gentle arc, then a tight turn; with ``resets``, put 0.4 m ahead every
    second, as a reset onto the clip does) followed the way the view does; its screen positions."""
    robot, heading, velocity, steps, screen = np.array([0.0, 0.0, 0.78]), 0.0, np.zeros(2), [], []
    for k in range(int(seconds / dt)):
        t = k * dt
        heading += (0.1 if t < 12 else 0.8) * dt
        step = np.array([np.cos(heading), np.sin(heading), 0.0]) * dt
        jumped = resets and k % int(1.0 / dt) == 0 and k > 0
        robot = robot + step + (0.4 * step / dt if jumped else 0.0)
        velocity = np.zeros(2) if jumped else velocity + (1 - np.exp(-dt / FOLLOW_TAU_S)) * (step[:2] / dt - velocity)
        new_position, look_at = follow_step(position, look_at, robot, np.inf if jumped else dt, velocity)
        steps.append(np.nan if jumped else np.linalg.norm(new_position - position))
        position = new_position
        if t > 1.0:
            screen.append(_screen(position, look_at, robot, fov, aspect))
    return np.array(screen), np.array(steps), position, look_at, robot


def test_the_follow_camera_keeps_a_walking_robot_in_the_middle_half():
    dt, fov, aspect = 1.0 / 25.0, np.radians(50.0), 16 / 9
    position, look_at = np.array([1.9, 1.3, 1.25]), np.array([0.0, 0.0, 0.75])
    screen, steps, position, look_at, robot = _walk(dt, 20.0, position, look_at, fov, aspect)
    assert np.abs(screen).max() < 0.3, np.abs(screen).max(axis=0)  # well inside the middle half
    assert np.nanmax(np.abs(np.diff(steps))) < 0.02  # metres per frame: eased, no jumps
    for _ in range(100):  # standing still: the camera settles with the robot left of the middle
        position, look_at = follow_step(position, look_at, robot, dt)
    assert -0.2 < _screen(position, look_at, robot, fov, aspect)[0] < -0.02


def test_resets_are_caught_up_at_once():
    dt, fov, aspect = 1.0 / 25.0, np.radians(50.0), 16 / 9
    screen, *_ = _walk(dt, 20.0, np.array([1.9, 1.3, 1.25]), np.array([0.0, 0.0, 0.75]), fov, aspect, resets=True)
    assert np.abs(screen).max() < 0.3, np.abs(screen).max(axis=0)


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
    assert min(distances) > GIZMO_SCALE  # no gizmo's arrow reaches another's centre
    assert targets[0, 2] > 1.1  # the head, not the torso link at the waist


def test_the_panel_learns_the_clip_and_performs_it(assets, tmp_path):
    """The Play tab's "Learn this clip": refused with no BFM anywhere (no job queued); with a BFM loaded, a
    residual job on the clip playing; once it ends its policy is offered for that clip, and "Perform with
    it" runs BFM + residual on the clip from its start."""
    import viser

    from studio.jobs import JobManager
    from studio.session import Session, SessionConfig, load_library
    from studio.testing import TEST_CLIPS, save_untrained_bfm, wait_for
    from studio.view import StudioView

    clip = TEST_CLIPS[0]
    session = Session(SessionConfig(clip=clip), library=load_library((clip,)))
    jobs = JobManager(tmp_path / "state", max_workers=1)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    view = StudioView(server, session, jobs, None, 800, True)
    jobs.start()
    try:
        with pytest.raises(ValueError, match="needs a BFM"):
            view._learn_clip()
        with pytest.raises(ValueError, match="no learned policy"):
            view._perform_clip()
        assert jobs.list() == [] and session.policy.kind == "none"

        session.load_checkpoint("bfm", str(save_untrained_bfm(tmp_path / "bfm.pt")))
        view.learn_iterations.value = 1
        job = view._learn_clip()
        assert job["kind"] == "residual" and job["params"]["clips"] == [clip] and job["params"]["iterations"] == 1
        assert job["params"]["bfm_checkpoint"] == str(tmp_path / "bfm.pt")
        done = wait_for(lambda: (j := jobs.get(job["id"]))["status"] not in ("queued", "running") and j, 240,
                        what="the residual job")
        assert done["status"] == "succeeded", done["error"]
        view._refresh_gui()
        assert view.learned.options == ("(none)", f"job/{job['id']}") and view.learned.value == f"job/{job['id']}"

        session.set_paused(True)
        session.seek(1.0)
        view._perform_clip()
        snap = session.snapshot()
        assert snap["policy"]["kind"] == "residual" and snap["policy"]["path"] == done["result"]["checkpoint"]
        assert snap["clip"] == clip and snap["time"] < 0.05 and not snap["paused"]
        assert f"learned {clip}" in status_lines(snap)[0]
    finally:
        jobs.shutdown()
        view.stop()
        server.stop()


def _click(button) -> None:
    """Press a panel button as a person's click does: viser runs its callbacks with the event."""
    import viser

    for callback in button._impl.update_cb:
        callback(viser.GuiEvent(client=None, client_id=None, target=button))


def test_the_sequence_timeline_lists_segments_and_follows_the_playing_one(assets, tmp_path):
    """The Sequence tab: each segment in order with its mode, goal source, length and blend-in; "Play"
    plays it and the segment playing is highlighted as it goes; "Stop" stops it."""
    import re

    import viser

    from studio.jobs import JobManager
    from studio.sequence import Segment
    from studio.session import Session, SessionConfig, load_library
    from studio.testing import TEST_CLIPS
    from studio.view import StudioView

    session = Session(SessionConfig(), library=load_library(TEST_CLIPS[:1]))
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    view = StudioView(server, session, JobManager(tmp_path / "state", max_workers=0), None, 800, True)
    try:
        view._refresh_gui()
        assert "No sequence loaded" in view.sequence_view.content
        _click(view.sequence_play)  # nothing to play: refused (a notification), nothing plays
        assert session.sequence_run is None

        session.set_sequence([Segment("tracking", seconds=0.2, blend_in=0.0),
                              Segment("locomotion", seconds=0.4, blend_in=0.2, velocity=(0.5, 0.0, 0.0)),
                              Segment("vr", seconds=0.3, blend_in=0.1, compose=("vr", "locomotion", 0.25))])
        view._refresh_gui()
        content = view.sequence_view.content

        def rows(text: str) -> list[str]:
            return re.findall(r'<tr data-segment="(\d)" style="([^"]*)">(.*?)</tr>', text)

        listed = rows(content)
        assert [r[0] for r in listed] == ["0", "1", "2"] and not any(r[1] for r in listed)
        assert "3 segments, 0.9 s · not playing" in content
        assert "tracking" in listed[0][2] and "the clip playing" in listed[0][2]
        assert "velocity +0.50, +0.00 m/s" in listed[1][2] and "0.4 s" in listed[1][2] and "0.2 s" in listed[1][2]
        assert "vr → locomotion (α 0.25)" in listed[2][2]

        session.set_paused(True)
        _click(view.sequence_play)
        highlighted = []
        for _ in range(40):  # 0.8 s at 50 Hz
            session.step(1)
            view._refresh_gui()
            lit = [r[0] for r in rows(view.sequence_view.content) if r[1]]
            assert len(lit) <= 1
            if lit and (not highlighted or highlighted[-1] != lit[0]):
                highlighted.append(lit[0])
        assert highlighted == ["0", "1", "2"], highlighted
        assert "playing segment 3 of 3" in view.sequence_view.content
        _click(view.sequence_stop)
        view._refresh_gui()
        assert session.sequence_run is None and "not playing" in view.sequence_view.content
        assert not any(r[1] for r in rows(view.sequence_view.content))
    finally:
        view.stop()
        server.stop()
