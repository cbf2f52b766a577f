"""The studio's session in process: the latent math of composition and modulation, the goal overrides,
changes reaching the next tick, and the simulation never taking the session down."""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
import pytest
import torch

from bfm.interface import INTERFACE, MaskError
from bfm.robot import G1
from bfm.rotations import quat_rotate_inverse, yaw_cross, yaw_quat
from studio import control
from studio.control import MODES, VR_TARGETS, Controls
from studio.job_kinds import JobKindError, validate_params
from studio.policy import CheckpointError, LoadedPolicy, bfm_for_jobs, preferred, recalled, scan_checkpoints
from studio.session import Session, SessionConfig, SessionError
from studio.testing import TEST_CLIPS


class SpyLatent:
    """A latent model whose prior mean is a fixed linear map of (masked goal, mask), so z can be checked."""

    latent = 8

    def __init__(self, fail: bool = False):
        g = torch.Generator().manual_seed(0)
        self.w_goal = torch.randn(INTERFACE.goal_dim, self.latent, generator=g)
        self.w_mask = torch.randn(INTERFACE.num_elements, self.latent, generator=g)
        self.masks: list[torch.Tensor] = []
        self.fail = fail
        self.action_anchor = "reference"

    def encode_prior(self, proprio, goal, mask):
        self.masks.append(mask.clone())
        mu = INTERFACE.masked(goal, mask) @ self.w_goal + mask.float() @ self.w_mask
        return mu, torch.ones_like(mu)

    def decode(self, proprio, z):
        if self.fail:
            raise RuntimeError("decoder exploded")
        return torch.zeros(proprio.shape[0], G1.num_joints)


@pytest.fixture(scope="module")
def library(assets):
    from studio.session import load_library

    return load_library(TEST_CLIPS)


@pytest.fixture
def session(library):
    return Session(SessionConfig(), library=library)


def _mu(model, proprio, goal, mask):
    m = torch.as_tensor(mask).expand(proprio.shape[0], -1)
    return model.encode_prior(proprio, goal, m)[0]


def test_composition_and_modulation_follow_the_paper(session):
    model, env = SpyLatent(), session.env
    proprio, goal = env.real_proprio(), env.control_goal()
    c = Controls(blend_enabled=True, blend_a="root_only", blend_b="keypoints_only", alpha=0.3, lam=0.5)
    z = control.latent(model, proprio, goal, c)
    mu_a, mu_b = _mu(model, proprio, goal, MODES["root_only"]), _mu(model, proprio, goal, MODES["keypoints_only"])
    empty = _mu(model, proprio, torch.zeros_like(goal), np.zeros(INTERFACE.num_elements, bool))
    composed = 0.7 * mu_a + 0.3 * mu_b
    torch.testing.assert_close(z, 1.5 * composed - 0.5 * empty)
    plain = control.latent(model, proprio, goal, Controls(mask=MODES["vr"]))
    torch.testing.assert_close(plain, _mu(model, proprio, goal, MODES["vr"]))


def test_vr_and_velocity_overrides_replace_their_goal_elements(session):
    env = session.env
    targets = np.array([[0.2, 0.1, 1.2], [0.1, 0.3, 0.9], [0.1, -0.3, 0.9]])
    c = Controls(vr_enabled=True, vr_targets=targets, velocity_enabled=True, velocity=np.array([0.4, -0.1, 0.2]))
    goal = control.build_goal(env, c)
    plain = env.control_goal()
    robot = env.robot
    # the head target is at the head: the torso keypoint the model tracks is HEAD_OFFSET below it
    expected = quat_rotate_inverse(yaw_quat(robot.root_quat), torch.tensor(targets[:1] - control.HEAD_OFFSET,
                                                                           dtype=torch.float32) - robot.root_pos)
    torso = next(e for e in INTERFACE.elements if e.name == "keypoints.torso").slice
    torch.testing.assert_close(goal[:, torso], expected)
    names = [e.name for e in INTERFACE.elements]
    for name, value in (("root.lin_vel.x", 0.4), ("root.lin_vel.y", -0.1), ("root.ang_vel.z", 0.2)):
        assert goal[0, INTERFACE.elements[names.index(name)].start] == pytest.approx(value)
    untouched = next(e for e in INTERFACE.elements if e.name == "joints.left_knee").slice
    torch.testing.assert_close(goal[:, untouched], plain[:, untouched])
    # for a model that reads the goal's rate: the clip's rate beside it, zero where the overrides hold still
    with_rate = control.build_goal(env, c, rate="reference")
    g = INTERFACE.goal_dim
    torch.testing.assert_close(with_rate[:, :g], goal)
    clip_rate = env.control_goal(rate="reference")[:, g:]
    assert torch.all(with_rate[:, g:][:, torso] == 0)
    torch.testing.assert_close(with_rate[:, g:][:, untouched], clip_rate[:, untouched])
    # seen from the moving robot, still targets move against its own motion
    seen = control.build_goal(env, c, rate="observed")
    robot = env.robot
    expected_rate = (quat_rotate_inverse(yaw_quat(robot.root_quat), -robot.root_lin_vel)
                     - yaw_cross(robot.root_ang_vel[:, 2:3], expected))
    torch.testing.assert_close(seen[:, g:][:, torso], expected_rate)
    assert clip_rate.abs().sum() > 0  # the session's clip moves


def test_a_mask_change_is_used_by_the_next_tick(session):
    spy = SpyLatent()
    session.policy = LoadedPolicy("bfm", spy, "spy.pt")
    session.tick()
    session.set_mode("locomotion")
    spy.masks.clear()
    session.tick()
    assert torch.equal(spy.masks[0][0], torch.as_tensor(MODES["locomotion"]))
    session.set_mask_bits({"joints.left_knee": True})
    session.tick()
    stats = session.stats()
    assert stats["change_to_action_ticks"]["max"] == 1
    assert session.snapshot()["mode"] == "custom" and len(session.snapshot()["latent"]) == SpyLatent.latent


def test_bad_commands_change_nothing(session):
    before = session.snapshot()
    with pytest.raises(MaskError):
        session.set_mask_bits({"joints.left_knee": False, "joints.tail": True})
    with pytest.raises(MaskError):
        session.set_mode("dance")
    with pytest.raises(SessionError):
        session.set_clip("no_such_clip")
    with pytest.raises(SessionError):
        session.set_vr(targets={"head": [np.nan, 0.0, 1.0]})
    with pytest.raises(SessionError):
        session.set_blend(mode_a="dance")
    after = session.snapshot()
    assert after["version"] == before["version"] and after["mask"] == before["mask"]
    assert after["vr"] == before["vr"] and after["clip"] == before["clip"]


def test_a_failing_model_resets_and_the_loop_goes_on(session):
    session.policy = LoadedPolicy("bfm", SpyLatent(fail=True), "spy.pt")
    ticks = session.ticks
    session.tick()
    session.tick()
    assert session.ticks == ticks + 2
    assert session.events[-1]["kind"] == "error" and "decoder exploded" in session.events[-1]["message"]


class NaNTracker:
    def __call__(self, env):
        return torch.full((env.num_envs, G1.num_joints), float("nan"))


def test_non_finite_targets_and_falls_reset_onto_the_clip(session):
    session.policy = LoadedPolicy("proxy", NaNTracker(), "nan.pt")
    session.tick()
    assert session.events[-1]["kind"] == "error" and np.all(np.isfinite(session.env.backend.qpos))
    session.unload_checkpoint()
    for _ in range(200):  # no model: the soft PD gains let the robot down within seconds
        session.tick()
    assert session.falls > 0 and any(e["kind"] == "fall" for e in session.events)
    assert session.env.robot.root_pos[0, 2] > 0.3  # reset onto the clip, standing again


def test_clip_end_restarts_and_headless_rollouts_report_metrics(session):
    session.seek(float(session.library.duration[session.clip_id]) - 0.05)
    for _ in range(4):
        session.tick()
    assert any(e["kind"] == "clip_end" for e in session.events) and session.time < 1.0
    result = session.rollout(list(TEST_CLIPS), seconds=0.3, mode="tracking")
    assert [r["clip"] for r in result["clips"]] == list(TEST_CLIPS)
    assert all(r["steps"] == 15 and r["mpkpe_mm"] > 0 for r in result["clips"])
    with pytest.raises(SessionError):
        session.rollout(["nope"], seconds=0.1)


def test_the_loop_holds_its_rate(session):
    session.start()
    time.sleep(1.0)
    session.stop()
    stats = session.stats()
    assert 35 <= stats["ticks"] <= 60 and stats["period_ms"]["p50"] == pytest.approx(20.0, abs=3.0)


def test_checkpoints_are_listed_by_the_kind_stored_in_them(tmp_path, session):
    (tmp_path / "proxy").mkdir()
    (tmp_path / "bfm").mkdir()
    torch.save({"kind": "bfm.cvae"}, tmp_path / "bfm" / "bfm.pt")
    torch.save({"kind": "bfm.cvae"}, tmp_path / "bfm" / "another.pt")
    torch.save({"kind": "bfm.proxy"}, tmp_path / "bfm" / "teacher.pt")  # a proxy, whatever its folder
    torch.save({"kind": "bfm.proxy.learner"}, tmp_path / "proxy" / "proxy_learner.pt")  # not a model
    torch.save({"kind": "bfm.cvae.train"}, tmp_path / "bfm" / "run_state.pt")  # a trainer's state
    (tmp_path / "proxy" / "junk.pt").write_bytes(b"not a torch file")
    os.utime(tmp_path / "bfm" / "teacher.pt", (time.time() + 60, time.time() + 60))  # newest: no matter
    entries = scan_checkpoints(tmp_path)
    assert {(e.id, e.kind) for e in entries} == {("bfm/bfm", "bfm"), ("bfm/another", "bfm"), ("bfm/teacher", "proxy")}
    assert preferred(entries).id == "bfm/bfm"  # the BFM named for its folder, not the newest file
    assert preferred(entries, str(tmp_path / "bfm" / "teacher.pt")).id == "bfm/teacher"  # remembered
    assert preferred(entries, "gone/away").id == "bfm/bfm"
    assert bfm_for_jobs(session.policy, entries) == str((tmp_path / "bfm" / "bfm.pt").resolve())
    with pytest.raises(CheckpointError, match="could not load bfm"):
        session.load_checkpoint("bfm", str(tmp_path / "proxy" / "junk.pt"))
    with pytest.raises(CheckpointError, match="unknown checkpoint kind"):
        session.load_checkpoint("dance", str(tmp_path / "proxy" / "junk.pt"))
    assert session.snapshot()["policy"]["kind"] == "none"


def test_the_last_loaded_checkpoint_is_remembered(tmp_path, library):
    from bfm.proxy.config import ProxyTrainConfig
    from bfm.proxy.policy import ProxyPolicy, build_actor

    session = Session(SessionConfig(state_dir=tmp_path / "state"), library=library)
    assert recalled(tmp_path / "state") is None
    config = ProxyTrainConfig()
    dim = session.env.privileged_dim
    path = ProxyPolicy(build_actor(dim, config.ppo), config, dim).save(tmp_path / "proxy" / "p.pt")
    session.load_checkpoint("proxy", str(path))
    session.unload_checkpoint()  # unloading keeps the memory of the last model loaded
    assert recalled(tmp_path / "state") == {"kind": "proxy", "path": str(path)}


def test_a_proxy_checkpoint_loads_and_drives_the_session(tmp_path, session):
    from bfm.proxy.config import ProxyTrainConfig
    from bfm.proxy.policy import ProxyPolicy, build_actor

    config = ProxyTrainConfig()
    dim = session.env.privileged_dim
    path = ProxyPolicy(build_actor(dim, config.ppo), config, dim).save(tmp_path / "proxy" / "p.pt")
    session.load_checkpoint("proxy", str(path))
    session.tick()
    snap = session.snapshot()
    assert snap["policy"]["kind"] == "proxy" and not snap["policy"]["latent"] and snap["notice"] == ""
    assert "once a BFM is loaded" in snap["latent_note"]


def test_job_parameters_are_validated():
    assert validate_params("imitation", {"clips": ["a"]})["steps"] == 200
    with pytest.raises(JobKindError, match="unknown job kind"):
        validate_params("dance", {})
    with pytest.raises(JobKindError, match="steps"):
        validate_params("imitation", {"clips": ["a"], "steps": 0})
    with pytest.raises(JobKindError, match="clips"):
        validate_params("imitation", {"clips": []})


def _heading(quat) -> float:
    w, x, y, z = (float(v) for v in quat)
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def test_modes_without_a_clip_run_with_no_clip_underneath(session):
    session.set_mode("vr")
    assert not session.snapshot()["on_clip"] and session.snapshot()["mode_label"] == "vr"
    start = session.time
    duration = float(session.library.duration[session.clip_id])
    for _ in range(int(duration / session.dt) + 20):  # longer than the clip
        session.tick()
    kinds = {e["kind"] for e in session.events}
    assert session.time == pytest.approx(start) and "clip_end" not in kinds
    assert all(np.isnan(m["keypoint_error_mm"]) for m in list(session.metrics)[-5:])  # no reference to compare
    session.set_mode("locomotion")
    assert not session.on_clip
    session.set_blend(True, mode_a="vr", mode_b="locomotion")
    session.set_vr(True)
    assert not session.on_clip and session.snapshot()["mode_label"].startswith("compose vr → locomotion")
    session.set_blend(False)
    session.set_mode("tracking")
    assert session.on_clip


def test_stand_where_the_robot_is_and_vr_targets_follow_it(session):
    session.set_mode("vr")
    session.snap_vr()
    head = session.snapshot()["vr"]["targets"]["head"]
    assert head[2] > session.env.robot.body_pos[0, G1.tracked_index(G1.vr_bodies)[0], 2] + 0.3  # at the head
    for _ in range(30):
        session.tick()
    root = session.env.backend.qpos[0, :7].copy()
    targets = session.controls.vr_targets.copy()
    local = quat_rotate_inverse(yaw_quat(torch.as_tensor(root[3:7])[None]),
                                torch.as_tensor(targets - [root[0], root[1], 0.0]))
    session.stand()
    after = session.env.backend.qpos[0]
    assert after[:2] == pytest.approx(root[:2]) and _heading(after[3:7]) == pytest.approx(_heading(root[3:7]), abs=1e-6)
    assert after[7:] == pytest.approx(G1.default_joint_pos) and session.events[-1]["kind"] == "stand"
    session.reset()  # onto the clip: elsewhere, and the targets go along, the same relative to the robot
    moved = session.env.backend.qpos[0, :7]
    local_after = quat_rotate_inverse(yaw_quat(torch.as_tensor(moved[3:7])[None]),
                                      torch.as_tensor(session.controls.vr_targets - [moved[0], moved[1], 0.0]))
    assert torch.allclose(local, local_after, atol=1e-6)
    session.set_mode("tracking")


def test_after_a_fall_the_setting_decides(session):
    with pytest.raises(SessionError):
        session.set_on_fall("dance")
    for action, kind in (("stand", "stand"), ("pause", "pause")):
        session.reset()
        session.set_paused(False)
        session.set_on_fall(action)
        before = session.falls
        for _ in range(300):  # no model: the robot goes down within seconds
            session.tick()
            if session.falls > before:
                break
        assert session.falls > before
        if kind == "pause":
            assert session.paused and "paused" in session.events[-1]["message"]
        else:
            assert session.env.backend.qpos[0, 7:] == pytest.approx(G1.default_joint_pos, abs=0.3)
            assert "standing up" in [e for e in session.events if e["kind"] == "fall"][-1]["message"]
    session.set_paused(False)
    session.set_on_fall("clip")


def test_clips_are_added_and_removed_incrementally(session):
    from bfm.motion.library import FrameTables

    clip = dataclasses.replace(session.library.clips[0], name="added_here")
    frames = FrameTables.of_clip(clip)
    session.set_clip(session.library.names[1])
    session.add_clip(clip, frames)
    assert session.library.names[-1] == "added_here" and session.clip_name == session.library.names[1]
    a = session.library.state(torch.tensor([2]), torch.tensor([0.4]))
    b = session.library.state(torch.tensor([0]), torch.tensor([0.4]))
    assert torch.allclose(a.body_pos, b.body_pos)
    with pytest.raises(SessionError):
        session.remove_clip(session.library.names[0])  # a fetched clip stays
    session.set_clip("added_here")
    session.remove_clip("added_here")
    assert "added_here" not in session.library.names and session.clip_id == 0
    session.tick()


def test_a_recording_keeps_the_motion_and_what_drove_it(tmp_path, session, monkeypatch):
    from bfm.motion.clip import load_clip
    from studio import recording
    from studio.recording import RecordingError, RecordingStore, csv_bytes

    session.set_mode("locomotion")
    session.set_velocity(vx=0.3)
    session.start_recording()
    with pytest.raises(SessionError):
        session.start_recording()
    for _ in range(30):
        session.tick()
    assert session.snapshot()["recording"]["frames"] == 30
    recorder = session.stop_recording()
    assert session.snapshot()["recording"] is None
    store = RecordingStore(tmp_path / "recordings")
    info = store.save(recorder, "walk_a_bit")
    assert info["frames"] == 30 and info["fps"] == 50.0
    clip = load_clip(store.path("walk_a_bit"))  # the project's clip format
    assert clip.num_frames == 30 and np.allclose(clip.root_pos[-1], session.env.backend.qpos[0, :3], atol=0.05)
    _, controls = store.load("walk_a_bit")
    vx = INTERFACE.element("root.lin_vel.x").start
    assert controls["goal"].shape == (30, INTERFACE.goal_dim) and np.allclose(controls["goal"][:, vx], 0.3)
    assert controls["mask"].shape == (30, INTERFACE.num_elements) and np.isnan(controls["latent"]).all()
    rows = csv_bytes(clip).decode().splitlines()
    assert rows[0].startswith("time,root_x") and len(rows) == 31 and len(rows[1].split(",")) == 8 + 29
    with pytest.raises(RecordingError):
        store.save(recorder, "walk_a_bit")  # the name is taken
    # a take across a reset (here: laid on its side, then stood up where it was) keeps the simulator's
    # velocities, so it still passes the checks of a clip that joins the library
    from studio.routes.clip_checks import check_clip

    session.start_recording()
    session.tick()
    with session.lock:
        qpos = session.env.backend.qpos[0].copy()
        qpos[3:7] = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)
        session.env.backend.set_state(np.array([0]), qpos[None], np.zeros((1, session.env.backend.model.nv)))
    session.tick()
    session.stand()
    for _ in range(3):
        session.tick()
    across, _ = session.stop_recording().to_clip("across_a_stand")
    assert np.abs(across.root_ang_vel).max() < 50.0
    check_clip(across)
    monkeypatch.setattr(recording, "MAX_FRAMES", 5)
    session.start_recording()
    for _ in range(10):
        session.tick()
    assert session.snapshot()["recording"] == {"frames": 5, "seconds": 0.1, "full": True}
    assert "stop it to keep it" in [e for e in session.events if e["kind"] == "recording"][-1]["message"]
    session.stop_recording()
    with pytest.raises(SessionError):
        session.stop_recording()
    session.set_mode("tracking")


def test_a_sequence_switches_segments_and_blends_the_latent(session):
    from studio.sequence import Segment

    spy = SpyLatent()
    session.policy = LoadedPolicy("bfm", spy, "spy.pt")
    segments = [Segment("locomotion", seconds=0.2, velocity=(0.0, 0.0, 0.0), blend_in=0.0),
                Segment("locomotion", seconds=0.2, velocity=(0.5, 0.0, 0.0), blend_in=0.1),
                Segment("locomotion", seconds=0.2, velocity=(0.0, 0.0, 0.8)),
                Segment("vr", seconds=0.2, vr={"right_hand": (0.0, 0.0, 0.4)}, lam=0.5)]
    with pytest.raises(SessionError):
        session.set_sequence([Segment("dance")])
    with pytest.raises(KeyError):
        session.set_sequence([Segment(clip="nope")])
    session.set_sequence(segments)
    session.play_sequence()
    assert session.events[-1]["kind"] == "sequence"
    vx = []
    for _ in range(10):
        session.tick()
        vx.append(float(session.controls.velocity[0]))
    assert vx[:10] == [0.0] * 10 and session.sequence_run.index == 0
    session.tick()  # segment 2 starts: its z is blended in over 0.1 s (5 ticks)
    z_new = control.latent(spy, session.env.real_proprio(), control.build_goal(session.env, session.controls),
                           session.controls)[0]
    assert session.controls.velocity[0] == 0.5 and not np.allclose(session.z, z_new.numpy(), atol=1e-4)
    for _ in range(5):
        session.tick()
    z_new = control.latent(spy, session.env.real_proprio(), control.build_goal(session.env, session.controls),
                           session.controls)[0]
    assert np.allclose(session.z, z_new.numpy(), atol=1e-4)  # blended in: this segment's own latent
    for _ in range(20):
        session.tick()
    assert session.controls.vr_enabled and session.controls.lam == 0.5 and not session.on_clip
    hand = session.controls.vr_targets[VR_TARGETS.index("right_hand")]
    assert hand[2] > session.env.robot.body_pos[0, G1.tracked_index(G1.vr_bodies)[2], 2] + 0.2  # raised
    for _ in range(12):
        session.tick()
    assert session.sequence_run is None and session.events[-1]["message"] == "the sequence ended"
    session.unload_checkpoint()
    session.set_mode("tracking")
