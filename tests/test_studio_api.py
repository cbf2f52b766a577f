"""The studio's REST API against a real uvicorn server in its own process: every endpoint's happy path
and its bad inputs, and the job system end to end (finish and load, cancel, a killed worker, the
concurrency limit, a server restart with the job store intact)."""

from __future__ import annotations

import io
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from studio.testing import TEST_CLIPS, StudioProcess, save_untrained_bfm, wait_for

CLIP = TEST_CLIPS[0]
LONG_JOB = {"kind": "imitation", "params": {"clips": [CLIP], "steps": 100000, "batch": 4, "save_every": 5}}


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory, assets):
    """A checkpoint folder with one (untrained) BFM, enough to exercise the latent paths."""
    root = tmp_path_factory.mktemp("checkpoints")
    save_untrained_bfm(root / "bfm" / "untrained.pt")
    return root


@pytest.fixture(scope="module")
def studio(tmp_path_factory, checkpoints):
    with StudioProcess(tmp_path_factory.mktemp("state"), "--checkpoint", "none", checkpoints=checkpoints) as proc:
        yield proc
        print("\n".join(proc.output[-60:]))  # shown when a test of this module failed


@pytest.fixture
def api(studio):
    with studio.client() as client:
        yield client


def ok(response, status: int = 200):
    assert response.status_code == status, response.text
    return response.json()


def refused(response, status: int):
    assert response.status_code == status, response.text
    assert response.json()["detail"]
    return response.json()


def test_session_says_no_checkpoint_and_serves_docs(api):
    assert ok(api.get("/api/health")) == {"ok": True}
    state = ok(api.get("/api/session"))
    assert state["notice"] == "no checkpoint loaded" and state["policy"]["kind"] == "none"
    assert state["clip"] == CLIP and state["mode"] == "tracking"
    assert "take effect once a BFM is loaded" in state["latent_note"]
    schema = ok(api.get("/openapi.json"))
    assert "/api/jobs/{job_id}/cancel" in schema["paths"] and "/api/control/mask" in schema["paths"]
    assert api.get("/docs").status_code == 200
    assert "Jobs" in api.get("/web/index.html").text and api.get("/").status_code in (200, 307)
    assert ok(api.get("/api/interface"))["goal_dim"] == 110
    assert set(ok(api.get("/api/info"))["modes"]) >= {"tracking", "vr", "locomotion"}


def test_pause_step_speed_and_reset(api):
    ok(api.post("/api/session/pause", json={"paused": True}))
    ticks = ok(api.get("/api/session"))["ticks"]
    stepped = ok(api.post("/api/session/step", json={"steps": 5}))
    assert stepped["ticks"] == ticks + 5
    refused(api.post("/api/session/step", json={"steps": 0}), 422)
    ok(api.post("/api/session/pause", json={"paused": False}))
    refused(api.post("/api/session/step", json={"steps": 1}), 409)
    assert ok(api.put("/api/session/speed", json={"speed": 1.5}))["speed"] == 1.5
    refused(api.put("/api/session/speed", json={"speed": -1}), 422)
    refused(api.put("/api/session/speed", json={"speed": "fast"}), 422)
    ok(api.put("/api/session/speed", json={"speed": 1.0}))
    state = ok(api.post("/api/session/reset", json={"clip": TEST_CLIPS[1], "time": 1.0}))
    assert state["clip"] == TEST_CLIPS[1] and abs(state["time"] - 1.0) < 0.2
    refused(api.post("/api/session/reset", json={"clip": "no_such_clip"}), 404)
    refused(api.post("/api/session/reset", json={"clip": CLIP, "extra": 1}), 422)
    ok(api.put("/api/goals/clip", json={"clip": CLIP, "time": 0.0}))
    stats = ok(api.get("/api/session/stats"))
    assert stats["tick_ms"]["n"] > 0 and stats["tick_ms"]["p50"] < 50
    assert isinstance(ok(api.get("/api/session/events")), list)
    assert isinstance(ok(api.get("/api/session/metrics")), list)
    assert ok(api.post("/api/session/stats/clear"))["tick_ms"]["n"] <= 2


def test_mode_and_mask(api):
    state = ok(api.put("/api/control/mode", json={"mode": "vr"}))
    assert state["mode"] == "vr" and state["vr"]["enabled"]
    assert set(state["mask"]) == {"keypoints.torso", "keypoints.left_hand", "keypoints.right_hand"}
    version = state["version"]
    refused(api.put("/api/control/mode", json={"mode": "dance"}), 422)
    refused(api.put("/api/control/mask", json={"elements": ["root.pos.w"]}), 422)
    refused(api.put("/api/control/mask", json={"bits": [1, 0]}), 422)
    refused(api.put("/api/control/mask", json={"bits": [2] * 60}), 422)
    refused(api.put("/api/control/mask", json={"elements": ["root"], "bits": [1] * 60}), 422)
    refused(api.patch("/api/control/mask", json={"changes": {"joints.tail": True}}), 422)
    assert ok(api.get("/api/session"))["version"] == version  # nothing changed
    state = ok(api.patch("/api/control/mask", json={"changes": {"joints.left_knee": True}}))
    assert state["mode"] == "custom" and "joints.left_knee" in state["mask"]
    state = ok(api.put("/api/control/mask", json={"bits": [1] * 12 + [0] * 48}))
    assert state["mode"] == "root_only"
    assert ok(api.put("/api/control/mask", json={"elements": ["root", "keypoints", "joints"]}))["mode"] == "tracking"


def test_goals(api):
    state = ok(api.put("/api/goals/vr", json={"enabled": True, "head": [0.1, 0.0, 1.1]}))
    assert state["vr"]["enabled"] and state["vr"]["targets"]["head"] == [0.1, 0.0, 1.1]
    refused(api.put("/api/goals/vr", json={"head": [0.1, 0.0]}), 422)
    refused(api.put("/api/goals/vr", json={"left_hand": [1e4, 0.0, 1.0]}), 422)
    refused(api.put("/api/goals/vr", json={"tail": [0.0, 0.0, 1.0]}), 422)
    snapped = ok(api.post("/api/goals/vr/snap"))["vr"]["targets"]["head"]
    assert snapped != [0.1, 0.0, 1.1]
    state = ok(api.put("/api/goals/velocity", json={"enabled": True, "vx": 0.5, "yaw_rate": -0.3}))
    assert state["velocity"] == {"enabled": True, "vx": 0.5, "vy": 0.0, "yaw_rate": -0.3}
    refused(api.put("/api/goals/velocity", json={"vx": 9.0}), 422)
    ok(api.put("/api/goals/velocity", json={"enabled": False}))
    ok(api.put("/api/goals/vr", json={"enabled": False}))
    assert abs(ok(api.put("/api/goals/time", json={"time": 2.0}))["time"] - 2.0) < 0.2
    refused(api.put("/api/goals/time", json={"time": -1.0}), 422)
    refused(api.put("/api/goals/clip", json={"clip": "nope"}), 404)


def test_blend_and_lambda_without_a_bfm(api):
    state = ok(api.put("/api/blend", json={"enabled": True, "mode_a": "root_only", "mode_b": "keypoints_only",
                                           "alpha": 0.25}))
    assert state["blend"] == {"enabled": True, "mode_a": "root_only", "mode_b": "keypoints_only", "alpha": 0.25,
                              "effective": False}
    refused(api.put("/api/blend", json={"alpha": 1.5}), 422)
    refused(api.put("/api/blend", json={"mode_a": "dance"}), 422)
    assert ok(api.put("/api/guidance", json={"lam": 0.5}))["lambda"] == {"value": 0.5, "effective": False}
    refused(api.put("/api/guidance", json={"lam": -0.5}), 422)
    ok(api.put("/api/blend", json={"enabled": False}))
    ok(api.put("/api/guidance", json={"lam": 0.0}))


def test_rollouts_and_evaluations(api):
    result = ok(api.post("/api/rollouts", json={"clips": list(TEST_CLIPS), "seconds": 0.5, "mode": "tracking",
                                                "save": True}))
    assert [r["clip"] for r in result["clips"]] == list(TEST_CLIPS)
    row = result["clips"][0]
    assert row["steps"] == 25 and np.isfinite(row["mpkpe_mm"]) and row["mpkpe_mm"] > 0
    assert result["policy"] == "no checkpoint loaded"
    refused(api.post("/api/rollouts", json={"clips": ["nope"]}), 404)
    refused(api.post("/api/rollouts", json={"clips": [CLIP], "seconds": 100}), 422)
    refused(api.post("/api/rollouts", json={"clips": [CLIP], "mask": ["bogus"]}), 422)
    refused(api.post("/api/rollouts", json={"clips": []}), 422)
    tables = ok(api.get("/api/evaluations"))
    assert any(t["name"] == result["saved"] for t in tables)


def _clip_file(name: str = "wave", frames: int = 30) -> bytes:
    from bfm.motion.clip import MotionClip
    from bfm.robot import G1, JOINT_NAMES_29, STAND_ROOT_HEIGHT

    joints = np.zeros((frames, 29))
    joints[:, G1.controlled_in_29] = G1.default_joint_pos
    joints[:, JOINT_NAMES_29.index("right_shoulder_roll_joint")] -= np.linspace(0, 1.0, frames)
    clip = MotionClip(name=name, fps=30.0, root_pos=np.tile([0.0, 0.0, STAND_ROOT_HEIGHT], (frames, 1)),
                      root_quat=np.tile([1.0, 0, 0, 0], (frames, 1)), joint_pos=joints)
    buf = io.BytesIO()
    np.savez(buf, fps=clip.fps, root_pos=clip.root_pos, root_quat=clip.root_quat, joint_pos=clip.joint_pos,
             joint_names=np.array(JOINT_NAMES_29), name=np.str_("../../../etc/evil"))
    return buf.getvalue()


def test_clips_list_inspect_and_upload(api, studio):
    names = [c["name"] for c in ok(api.get("/api/clips"))]
    assert names == list(TEST_CLIPS)
    info = ok(api.get(f"/api/clips/{CLIP}"))
    assert info["fps"] == 50.0 and info["duration"] > 1.0
    refused(api.get("/api/clips/nope"), 404)
    added = ok(api.post("/api/clips", files={"file": ("../../wave up.npz", _clip_file())}), 201)
    assert added["name"] == "wave_up" and added["frames"] == 30
    stored = list((studio.state_dir / "clips").glob("*.npz"))
    assert [p.name for p in stored] == ["wave_up.npz"]
    assert "wave_up" in [c["name"] for c in ok(api.get("/api/clips"))]
    refused(api.post("/api/clips", files={"file": ("wave up.npz", _clip_file())}), 409)
    refused(api.post("/api/clips", files={"file": ("junk.npz", b"not a zip file")}), 422)
    refused(api.post("/api/clips", files={"file": ("big.npz", b"\0" * (21 * 1024 * 1024))}), 413)
    assert sorted(p.name for p in (studio.state_dir / "clips").iterdir()) == ["wave_up.npz"]  # no leftovers
    ok(api.put("/api/goals/clip", json={"clip": "wave_up"}))
    assert [c["uploaded"] for c in ok(api.get("/api/clips"))] == [False, False, True]
    refused(api.delete(f"/api/clips/{CLIP}"), 409)  # fetched clips stay
    refused(api.delete("/api/clips/nope"), 404)
    assert ok(api.delete("/api/clips/wave_up")) == {"deleted": "wave_up"}
    assert ok(api.get("/api/session"))["clip"] == CLIP  # it played the deleted clip: back to the first
    assert not list((studio.state_dir / "clips").glob("*.npz"))
    ok(api.post("/api/clips", files={"file": ("wave up.npz", _clip_file())}), 201)  # the name is free again


def test_parallel_uploads_are_all_answered(api, studio):
    import concurrent.futures

    def upload(k: int) -> int:
        with studio.client(timeout=120.0) as client:
            return client.post("/api/clips", files={"file": (f"burst_{k}.npz", _clip_file())}).status_code

    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        statuses = list(pool.map(upload, range(8)))
    assert set(statuses) <= {201, 429} and statuses.count(201) >= 4, statuses
    added = [c["name"] for c in ok(api.get("/api/clips")) if c["name"].startswith("burst_")]
    assert len(added) == statuses.count(201)
    for name in added:
        ok(api.delete(f"/api/clips/{name}"))


def test_uploading_while_the_robot_runs_keeps_the_loop_in_time(api):
    """Clips prepared in the upload worker (a fetched one, then a 5,000-frame one) leave the 50 Hz loop
    its tick p99 within 20 ms meanwhile."""
    from bfm.motion.library import split_paths

    fetched = next(p for p in split_paths("all") if p.stem == TEST_CLIPS[1]).read_bytes()
    ok(api.post("/api/session/pause", json={"paused": False}))
    ok(api.post("/api/session/stats/clear"))
    for k, data in enumerate((fetched, _clip_file("long", frames=5000))):
        assert ok(api.post("/api/clips", files={"file": (f"loop_check_{k}.npz", data)}), 201)["frames"] > 100
    stats = ok(api.get("/api/session/stats"))
    print("ticks while uploading:", stats["tick_ms"])
    assert stats["tick_ms"]["n"] > 25 and stats["tick_ms"]["p99"] <= 20.0, stats
    for k in range(2):
        ok(api.delete(f"/api/clips/loop_check_{k}"))


def test_record_download_and_add_to_the_library(api, studio):
    from bfm.motion.clip import load_clip

    refused(api.post("/api/recording/stop", json={}), 409)  # nothing to stop
    ok(api.post("/api/session/pause", json={"paused": False}))
    ok(api.post("/api/recording/start"))
    refused(api.post("/api/recording/start"), 409)
    wait_for(lambda: (ok(api.get("/api/session"))["recording"] or {}).get("frames", 0) > 20, 20, what="frames")
    refused(api.post("/api/recording/stop", json={"name": "../up"}), 422)
    refused(api.post("/api/recording/stop", json={"name": ".hidden"}), 422)
    kept = ok(api.post("/api/recording/stop", json={"name": "take_1"}), 201)
    assert kept["name"] == "take_1" and kept["frames"] > 20 and kept["fps"] == 50.0
    assert [r["name"] for r in ok(api.get("/api/recordings"))["recordings"]] == ["take_1"]
    npz = api.get("/api/recordings/take_1/download", params={"format": "npz"})
    assert npz.status_code == 200 and "take_1.npz" in npz.headers["content-disposition"]
    path = studio.state_dir / "downloaded.npz"
    path.write_bytes(npz.content)
    assert load_clip(path).num_frames == kept["frames"]
    assert {"goal", "mask", "latent"} <= set(np.load(path).files)
    csv = api.get("/api/recordings/take_1/download", params={"format": "csv"})
    assert csv.status_code == 200 and csv.text.startswith("time,root_x")
    assert len(csv.text.splitlines()) == kept["frames"] + 1
    bvh = api.get("/api/recordings/take_1/download", params={"format": "bvh"})
    assert bvh.status_code == 200 and bvh.text.startswith("HIERARCHY\nROOT pelvis")
    from bfm.motion.bvh_export import clip_from_bvh
    from bfm.retarget.bvh import parse_bvh

    again = clip_from_bvh(parse_bvh(bvh.text))  # read back with the project's own BVH reader
    assert np.abs(again.joint_pos - load_clip(path).joint_pos).max() < 1e-5
    mjlab = api.get("/api/recordings/take_1/download", params={"format": "mjlab"})
    assert mjlab.status_code == 200 and "take_1.mjlab.npz" in mjlab.headers["content-disposition"]
    (studio.state_dir / "mjlab.npz").write_bytes(mjlab.content)
    assert load_clip(studio.state_dir / "mjlab.npz").num_frames == kept["frames"]  # imported back
    refused(api.get("/api/recordings/take_1/download", params={"format": "fbx"}), 422)
    refused(api.get("/api/recordings/nope/download"), 404)
    added = ok(api.post("/api/recordings/take_1/to_library"), 201)
    assert added["name"] == "take_1" and added["uploaded"]
    refused(api.post("/api/recordings/take_1/to_library"), 409)
    ok(api.delete("/api/clips/take_1"))
    assert ok(api.delete("/api/recordings/take_1")) == {"deleted": "take_1"}
    refused(api.get("/api/recordings/take_1"), 404)


def test_a_sequence_saved_loaded_and_played(api):
    example = ok(api.get("/openapi.json"))["components"]["schemas"]["SequenceRequest"]["examples"][0]
    refused(api.post("/api/sequence/play", json={}), 409)  # nothing to play yet
    refused(api.put("/api/sequence", json={"segments": []}), 422)
    problem = refused(api.put("/api/sequence", json={"segments": [{"mode": "vr", "seconds": 1.0,
                                                                  "vr": {"head": [0, 0, 9]}}]}), 422)
    assert "head" in str(problem)
    refused(api.put("/api/sequence", json={"segments": [{"mode": "tracking", "seconds": 1.0, "clip": "nope"}]}), 404)
    refused(api.put("/api/sequence", json={"segments": [{"mode": "tracking", "seconds": 100.0}] * 7}), 400)  # > 600 s
    saved = ok(api.put("/api/sequence", json=example))
    assert len(saved["segments"]) == 4 and saved["playing"] is None
    reloaded = ok(api.put("/api/sequence", json={"segments": saved["segments"]}))
    assert reloaded["segments"] == saved["segments"]
    ok(api.post("/api/session/pause", json={"paused": False}))
    state = ok(api.post("/api/sequence/play", json={"standing": True}))
    assert state["sequence"]["segments"] == 4
    wait_for(lambda: (ok(api.get("/api/sequence"))["playing"] or {}).get("segment", -1) >= 0, 10, what="playing")
    refused(api.put("/api/sequence", json=example), 409)  # not while it plays
    assert ok(api.get("/api/session"))["velocity"]["enabled"]
    ok(api.post("/api/sequence/stop"))
    assert ok(api.get("/api/sequence"))["playing"] is None
    ok(api.put("/api/control/mode", json={"mode": "tracking"}))


def test_stand_and_what_a_fall_does(api):
    refused(api.put("/api/session/on_fall", json={"on_fall": "dance"}), 422)
    state = ok(api.put("/api/session/on_fall", json={"on_fall": "stand"}))
    assert state["on_fall"] == "stand"
    assert ok(api.post("/api/session/stand"))["last_event"]["kind"] == "stand"
    state = ok(api.put("/api/control/mode", json={"mode": "locomotion"}))
    assert not state["on_clip"] and state["mode_label"] == "locomotion"
    ok(api.put("/api/control/mode", json={"mode": "tracking"}))
    ok(api.put("/api/session/on_fall", json={"on_fall": "clip"}))


def test_bvh_upload_is_retargeted(api, studio):
    from test_retarget import lafan_like_bvh

    added = ok(api.post("/api/clips", files={"file": ("walk capture.bvh", lafan_like_bvh(frames=30).encode())}), 201)
    assert added["name"] == "walk_capture" and added["frames"] == 30
    report = added["retarget_report"]
    assert report["joint_limit_violations"] == 0
    assert (studio.state_dir / "clips" / "walk_capture.npz").exists()
    refused(api.post("/api/clips", files={"file": ("broken.bvh", b"HIERARCHY\nROOT Hips\n{")}), 422)
    assert not list((studio.state_dir / "clips").glob(".upload-*"))


def test_checkpoints_list_load_and_latent_controls(api):
    listed = ok(api.get("/api/checkpoints"))
    assert [c["id"] for c in listed["checkpoints"]] == ["bfm/untrained"] and listed["preferred"] == "bfm/untrained"
    refused(api.post("/api/checkpoints/load", json={"id": "bfm/missing"}), 404)
    state = ok(api.post("/api/checkpoints/load", json={"id": "bfm/untrained"}))
    assert state["policy"]["kind"] == "bfm" and state["policy"]["latent"] and state["notice"] == ""
    state = ok(api.put("/api/blend", json={"enabled": True, "alpha": 0.5}))
    assert state["blend"]["effective"]
    ok(api.put("/api/guidance", json={"lam": 0.5}))
    wait_for(lambda: ok(api.get("/api/session"))["latent"], what="a latent from the BFM")
    assert len(ok(api.get("/api/session"))["latent"]) == 64
    result = ok(api.post("/api/rollouts", json={"clips": [CLIP], "seconds": 0.2, "mode": "vr", "lam": 0.5}))
    assert result["mode"] == "vr" and result["lambda"] == 0.5
    ok(api.put("/api/blend", json={"enabled": False}))
    ok(api.put("/api/guidance", json={"lam": 0.0}))


def _finished(api, job_id: str, timeout: float = 120.0) -> dict:
    return wait_for(lambda: (j := ok(api.get(f"/api/jobs/{job_id}")))["status"] in
                    ("succeeded", "failed", "cancelled", "interrupted") and j, timeout, what=f"job {job_id}")


def test_tsne_compute_and_fetch(api):
    job = ok(api.post("/api/tsne", json={"clips": list(TEST_CLIPS), "seconds": 1.0, "stride": 2}), 202)
    assert job["params"]["checkpoint_kind"] == "bfm"  # the loaded BFM's latents
    done = _finished(api, job["id"])
    assert done["status"] == "succeeded", done["error"]
    view = ok(api.get("/api/tsne"))
    assert view["available"] and view["space"] == "latent" and len(view["points"]) == 50
    assert view["live"] is not None and len(view["live"]) == 2
    figure = api.get("/api/tsne/figure.png")
    assert figure.status_code == 200 and figure.content[:4] == b"\x89PNG"
    refused(api.post("/api/tsne", json={"seconds": 0}), 422)
    ok(api.post("/api/checkpoints/unload"))


def _zombies(pid: int) -> list[int]:
    """Child processes of ``pid`` that exited and were never waited for."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] == "Z" and int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def test_job_submitted_progresses_finishes_and_loads(api, studio):
    refused(api.post("/api/jobs", json={"kind": "dance", "params": {}}), 422)
    refused(api.post("/api/jobs", json={"kind": "imitation", "params": {"clips": [CLIP], "steps": -1}}), 422)
    refused(api.post("/api/jobs", json={"kind": "imitation", "params": {"clips": ["nope"]}}), 404)
    refused(api.post("/api/jobs", json={"kind": "imitation", "params": {"clips": [CLIP], "bogus": 1}}), 422)
    assert {k["kind"] for k in ok(api.get("/api/jobs/kinds"))} >= {"imitation", "tsne"}
    job = ok(api.post("/api/jobs", json={"kind": "imitation", "params": {"clips": [CLIP], "steps": 40,
                                                                         "batch": 16}}), 201)
    assert job["status"] in ("queued", "running")
    seen = wait_for(lambda: (j := ok(api.get(f"/api/jobs/{job['id']}")))["progress"] > 0 and j, 90,
                    what="progress")
    assert seen["status"] in ("running", "succeeded")
    done = _finished(api, job["id"])
    assert done["status"] == "succeeded", done["error"]
    assert done["progress"] == 1.0 and done["result"]["steps"] == 40
    curve = ok(api.get(f"/api/jobs/{job['id']}/curve"))
    assert [p["step"] for p in curve] == list(range(1, 41)) and all(np.isfinite(p["loss"]) for p in curve)
    assert "registered imitation checkpoint" in api.get(f"/api/jobs/{job['id']}/logs").text
    with api.stream("GET", f"/api/jobs/{job['id']}/events") as stream:
        text = "".join(stream.iter_text())
    assert "event: job" in text and "event: log" in text and "event: end" in text
    ids = [c["id"] for c in ok(api.get("/api/checkpoints"))["checkpoints"]]
    assert f"job/{job['id']}" in ids
    state = ok(api.post(f"/api/jobs/{job['id']}/load"))
    assert state["policy"]["kind"] == "imitation" and state["notice"] == ""
    wait_for(lambda: not _zombies(studio.proc.pid), 5, what="the finished worker reaped")
    refused(api.get("/api/jobs/20990101-000000-abcdef"), 404)
    refused(api.get("/api/jobs/nope"), 422)  # not a job id at all
    ok(api.post("/api/checkpoints/unload"))


def test_residual_fine_tuning_job_on_the_bfm(api):
    """A residual job on a clip; its policy is then listed for that clip (and no other) and performs it."""
    other = TEST_CLIPS[1]
    refused(api.post("/api/jobs", json={"kind": "residual", "params": {"clips": [CLIP], "iterations": 0}}), 422)
    before = {p["id"] for p in ok(api.get(f"/api/clips/{CLIP}/residuals"))}
    refused(api.get("/api/clips/nope/residuals"), 404)
    job = ok(api.post("/api/jobs", json={"kind": "residual", "params": {"clips": [CLIP], "iterations": 1,
                                                                        "num_envs": 4}}), 201)
    assert job["params"]["bfm_checkpoint"].endswith("bfm/untrained.pt")  # the newest BFM found
    done = _finished(api, job["id"], 180)
    assert done["status"] == "succeeded", done["error"]
    assert done["result"]["kind"] == "residual" and done["result"]["iterations"] == 1
    assert ok(api.get(f"/api/jobs/{job['id']}/curve"))[0]["step"] == 1
    state = ok(api.post(f"/api/jobs/{job['id']}/load"))
    assert state["policy"]["kind"] == "residual" and not state["policy"]["latent"]
    assert state["policy"]["clips"] == [CLIP] and CLIP in state["policy"]["label"]
    ok(api.post("/api/checkpoints/unload"))

    policy = f"job/{job['id']}"
    listed = ok(api.get(f"/api/clips/{CLIP}/residuals"))
    assert [p["id"] for p in listed if p["id"] not in before] == [policy]
    assert listed[0]["id"] == policy and listed[0]["clips"] == [CLIP] and not listed[0]["loaded"]
    assert policy not in {p["id"] for p in ok(api.get(f"/api/clips/{other}/residuals"))}
    # refused, changing nothing: an unknown clip or policy, a BFM, a policy that learned another clip
    ok(api.put("/api/goals/clip", json={"clip": other, "time": 0.5}))
    refused(api.post("/api/clips/nope/perform", json={"policy": policy}), 404)
    refused(api.post(f"/api/clips/{CLIP}/perform", json={"policy": "job/20990101-000000-abcdef"}), 404)
    assert "not a residual" in refused(api.post(f"/api/clips/{CLIP}/perform", json={"policy": "bfm/untrained"}),
                                       422)["detail"]
    assert "learned" in refused(api.post(f"/api/clips/{other}/perform", json={"policy": policy}), 422)["detail"]
    refused(api.post(f"/api/clips/{CLIP}/perform", json={"policy": 3}), 422)
    refused(api.post(f"/api/clips/{CLIP}/perform", json={}), 422)
    state = ok(api.get("/api/session"))
    assert state["policy"]["kind"] == "none" and state["clip"] == other
    # performed: the residual policy drives the robot on its clip, from the start, running
    ok(api.post("/api/session/pause", json={"paused": True}))
    state = ok(api.post(f"/api/clips/{CLIP}/perform", json={"policy": policy}))
    assert state["policy"]["kind"] == "residual" and state["policy"]["path"] == done["result"]["checkpoint"]
    assert state["clip"] == CLIP and state["time"] < 0.2 and not state["paused"]
    assert ok(api.get(f"/api/clips/{CLIP}/residuals"))[0]["loaded"]
    ok(api.post("/api/checkpoints/unload"))


def _running_with_progress(api, job_id: str) -> dict:
    return wait_for(lambda: (j := ok(api.get(f"/api/jobs/{job_id}")))["status"] == "running"
                    and j["progress"] > 0 and j, 90, what=f"job {job_id} to make progress")


def test_job_cancelled_and_concurrency_limit(api):
    first = ok(api.post("/api/jobs", json=LONG_JOB), 201)
    second = ok(api.post("/api/jobs", json=LONG_JOB), 201)
    _running_with_progress(api, first["id"])
    assert ok(api.get(f"/api/jobs/{second['id']}"))["status"] == "queued"  # one worker at a time
    ok(api.post(f"/api/jobs/{second['id']}/cancel"))
    assert ok(api.get(f"/api/jobs/{second['id']}"))["status"] == "cancelled"
    ok(api.post(f"/api/jobs/{first['id']}/cancel"))
    done = _finished(api, first["id"], 30)
    assert done["status"] == "cancelled"
    refused(api.post(f"/api/jobs/{first['id']}/cancel"), 409)
    refused(api.post(f"/api/jobs/{first['id']}/load"), 409)
    assert "stopped: cancelled" in api.get(f"/api/jobs/{first['id']}/logs").text


def test_job_whose_worker_is_killed_fails_with_its_log(api):
    job = ok(api.post("/api/jobs", json=LONG_JOB), 201)
    running = _running_with_progress(api, job["id"])
    os.kill(running["pid"], signal.SIGKILL)
    done = _finished(api, job["id"], 30)
    assert done["status"] == "failed" and "killed by a signal" in done["message"]
    assert "log tail" in done["error"] and "imitation on" in done["error"]


def test_server_restart_keeps_the_store_and_resumes(tmp_path, assets):
    state = tmp_path / "state"
    with StudioProcess(state, "--checkpoint", "none") as first, first.client() as api:
        job = ok(api.post("/api/jobs", json=LONG_JOB), 201)
        queued = ok(api.post("/api/jobs", json=LONG_JOB), 201)
        ok(api.post(f"/api/jobs/{queued['id']}/cancel"))
        wait_for(lambda: (state / "jobs" / job["id"] / "train_state.pt").exists(), 90, what="a checkpoint")
        first.stop()
    with StudioProcess(state, "--checkpoint", "none") as second, second.client() as api:
        jobs = {j["id"]: j for j in ok(api.get("/api/jobs"))}
        assert jobs[queued["id"]]["status"] == "cancelled" and jobs[job["id"]]["params"]["steps"] == 100000
        wait_for(lambda: "resumed at step" in api.get(f"/api/jobs/{job['id']}/logs").text, 90, what="resume")
        resumed = ok(api.get(f"/api/jobs/{job['id']}"))
        assert resumed["attempts"] == 2 and resumed["resume"] and resumed["status"] == "running"
        assert "stopped: interrupted" in api.get(f"/api/jobs/{job['id']}/logs").text
        ok(api.post(f"/api/jobs/{job['id']}/cancel"))
        assert _finished(api, job["id"], 30)["status"] == "cancelled"


def test_a_fresh_start_loads_the_bfm_and_a_restart_the_last_model(tmp_path, checkpoints):
    """As after a clone: the BFM named for its folder loads with no flag, though a proxy beside it is
    newer; a learner file is not a model; a residual job names no BFM and gets the loaded one; after
    another model is loaded, the next start loads that one."""
    import shutil
    import time as clock

    import torch

    root = tmp_path / "checkpoints"
    (root / "bfm").mkdir(parents=True)
    (root / "proxy").mkdir()
    shutil.copy(checkpoints / "bfm" / "untrained.pt", root / "bfm" / "bfm.pt")
    shutil.copy(checkpoints / "bfm" / "untrained.pt", root / "bfm" / "other.pt")
    torch.save({"kind": "bfm.proxy.learner"}, root / "proxy" / "proxy_learner.pt")
    os.utime(root / "bfm" / "other.pt", (clock.time() + 60, clock.time() + 60))
    state = tmp_path / "state"
    with StudioProcess(state, "--workers", "0", checkpoints=root) as first, first.client() as api:
        loaded = ok(api.get("/api/session"))["policy"]
        assert loaded["kind"] == "bfm" and loaded["path"].endswith("bfm/bfm.pt")
        listed = ok(api.get("/api/checkpoints"))
        assert sorted(c["id"] for c in listed["checkpoints"]) == ["bfm/bfm", "bfm/other"]
        job = ok(api.post("/api/jobs", json={"kind": "residual", "params": {"clips": [CLIP], "iterations": 1}}), 201)
        assert job["params"]["bfm_checkpoint"] == loaded["path"]
        ok(api.post("/api/checkpoints/load", json={"id": "bfm/other"}))
    with StudioProcess(state, "--workers", "0", checkpoints=root) as second, second.client() as api:
        assert ok(api.get("/api/session"))["policy"]["path"].endswith("bfm/other.pt")
