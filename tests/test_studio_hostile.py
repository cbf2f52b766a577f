"""Hostile input against a real studio: non-finite and out-of-range numbers, wrong types, oversized and
malformed uploads, unknown names, cross-site requests and, off loopback, requests without the token.
Every answer is a 4xx that names the field, reveals no server path and echoes no upload; the connection
stays usable, nothing is left behind, and the control loop still runs at 50 Hz afterwards."""

from __future__ import annotations

import io
import re
import zipfile

import httpx
import numpy as np
import pytest

from studio.testing import TEST_CLIPS, StudioProcess

CLIP = TEST_CLIPS[0]
NON_FINITE = ("NaN", "Infinity", "-Infinity", "1e309", "-1e309")
# (method, path, body with {x} where the hostile number goes, the field the refusal must name)
NUMBER_FIELDS = [
    ("PUT", "/api/goals/vr", '{"head": [0.0, {x}, 1.0]}', "head"),
    ("PUT", "/api/goals/velocity", '{"vx": {x}}', "vx"),
    ("PUT", "/api/guidance", '{"lam": {x}}', "lam"),
    ("PUT", "/api/blend", '{"alpha": {x}}', "alpha"),
    ("PUT", "/api/session/speed", '{"speed": {x}}', "speed"),
    ("PUT", "/api/goals/time", '{"time": {x}}', "time"),
    ("PUT", "/api/goals/clip", '{"clip": "' + CLIP + '", "time": {x}}', "time"),
    ("POST", "/api/session/reset", '{"time": {x}}', "time"),
    ("POST", "/api/session/step", '{"steps": {x}}', "steps"),
    ("POST", "/api/rollouts", '{"clips": ["' + CLIP + '"], "seconds": {x}}', "seconds"),
    ("POST", "/api/rollouts", '{"clips": ["' + CLIP + '"], "lam": {x}}', "lam"),
    ("POST", "/api/rollouts", '{"clips": ["' + CLIP + '"], "blend": {"alpha": {x}}}', "alpha"),
    ("POST", "/api/tsne", '{"seconds": {x}}', "seconds"),
    ("POST", "/api/tsne", '{"perplexity": {x}}', "perplexity"),
    ("POST", "/api/jobs", '{"kind": "imitation", "params": {"clips": ["' + CLIP + '"], "learning_rate": {x}}}',
     "learning_rate"),
]
OUT_OF_RANGE = ("1e6", "-1e6", "1e300")
WRONG_TYPES = [
    ("PUT", "/api/guidance", {"lam": False}), ("PUT", "/api/guidance", {"lam": "0.5"}),
    ("PUT", "/api/session/speed", {"speed": False}), ("POST", "/api/session/pause", {"paused": 0}),
    ("POST", "/api/session/pause", {"paused": "true"}), ("PUT", "/api/goals/velocity", {"vx": "0.5"}),
    ("PUT", "/api/goals/velocity", {"enabled": "yes"}), ("PUT", "/api/goals/vr", {"enabled": 1}),
    ("PUT", "/api/goals/vr", {"head": "up"}), ("PUT", "/api/goals/vr", {"head": [0, 0]}),
    ("PUT", "/api/goals/vr", {"head": [0, 0, "1"]}), ("POST", "/api/session/step", {"steps": True}),
    ("POST", "/api/session/step", {"steps": 1.5}), ("PUT", "/api/control/mode", {"mode": 3}),
    ("PUT", "/api/control/mask", {"bits": [True] * 60}), ("PUT", "/api/control/mask", {"elements": "root"}),
    ("PATCH", "/api/control/mask", {"changes": {"root": 1}}), ("PUT", "/api/blend", {"enabled": "on"}),
    ("POST", "/api/rollouts", {"clips": CLIP}), ("POST", "/api/rollouts", {"clips": [CLIP], "save": "yes"}),
    ("POST", "/api/tsne", {"clips": CLIP}), ("POST", "/api/checkpoints/load", {"id": 5}),
    ("POST", "/api/jobs", {"kind": "residual", "params": {"clips": 5}}),
    ("POST", "/api/jobs", {"kind": "residual", "params": {"clips": "walk"}}),
    ("POST", "/api/jobs", {"kind": "imitation", "params": {"clips": [CLIP], "seed": 1e30}}),
    ("POST", "/api/jobs", {"kind": "imitation", "params": {"clips": [CLIP], "seed": 2**40}}),
    ("POST", "/api/jobs", {"kind": "imitation", "params": {"clips": [CLIP], "steps": "10"}}),
    ("POST", "/api/jobs", {"kind": "dance", "params": {}}), ("POST", "/api/jobs", {"kind": "imitation"}),
    ("PUT", "/api/guidance", [0.5]), ("PUT", "/api/guidance", None), ("PUT", "/api/guidance", {}),
]
UNKNOWN_NAMES = [
    ("GET", "/api/clips/nope", None, 404), ("GET", "/api/jobs/20990101-000000-abcdef", None, 404),
    ("GET", "/api/jobs/../../etc/passwd", None, 404), ("GET", "/api/jobs/nope", None, 422),
    ("PUT", "/api/goals/clip", {"clip": "nope"}, 404), ("POST", "/api/session/reset", {"clip": "nope"}, 404),
    ("POST", "/api/rollouts", {"clips": ["nope"]}, 404), ("POST", "/api/tsne", {"clips": ["nope"]}, 404),
    ("POST", "/api/jobs", {"kind": "residual", "params": {"clips": ["nope"]}}, 404),
    ("POST", "/api/jobs", {"kind": "imitation", "params": {"clips": ["nope"]}}, 404),
    ("POST", "/api/checkpoints/load", {"id": "../../etc/passwd"}, 404),
    ("POST", "/api/jobs", {"kind": "residual", "params": {"clips": [CLIP], "bfm_checkpoint": "/etc/passwd"}}, 404),
    ("POST", "/api/jobs", {"kind": "residual", "params": {"clips": [CLIP], "bfm_checkpoint": "proxy/not_a_bfm"}},
     422),
    ("POST", "/api/jobs", {"kind": "tsne", "params": {"clips": [CLIP], "checkpoint_path": "/etc/passwd"}}, 404),
    ("PUT", "/api/control/mode", {"mode": "dance"}, 422),
    ("PATCH", "/api/control/mask", {"changes": {"tail": True}}, 422),
    ("PUT", "/api/blend", {"mode_a": "dance"}, 422),
    ("POST", "/api/rollouts", {"clips": [CLIP], "mask": ["tail"]}, 422),
]


@pytest.fixture(scope="module")
def studio(tmp_path_factory, assets):
    root = tmp_path_factory.mktemp("hostile")
    (root / "checkpoints" / "proxy").mkdir(parents=True)
    import torch

    # listed by the kind stored in it (a proxy), so naming it as a residual job's BFM is refused as such
    torch.save({"kind": "bfm.proxy"}, root / "checkpoints" / "proxy" / "not_a_bfm.pt")
    (root / "checkpoints" / "proxy" / "junk.pt").write_bytes(b"not a checkpoint")  # not listed at all
    with StudioProcess(root / "state", "--checkpoint", "none", "--workers", "0",
                       checkpoints=root / "checkpoints") as proc:
        yield proc
        print("\n".join(proc.output[-40:]))


@pytest.fixture
def api(studio):
    def no_server_error(response: httpx.Response) -> None:
        assert response.status_code < 500, f"{response.request.method} {response.request.url}: {response.status_code}"

    with httpx.Client(base_url=studio.api, timeout=60, event_hooks={"response": [no_server_error]}) as client:
        yield client


def refused(response: httpx.Response, status: int, field: str | None = None) -> str:
    assert response.status_code == status, f"{response.request.url}: {response.status_code} {response.text[:300]}"
    detail = response.json()["detail"]
    assert detail and "/tmp" not in detail and "/work" not in detail and ".upload-" not in detail, detail
    if field is not None:
        assert field in detail, detail
    return detail


def still_answers(api: httpx.Client) -> None:
    assert api.get("/api/health").json() == {"ok": True}  # on the same connection


def test_non_finite_and_out_of_range_numbers(api):
    version = api.get("/api/session").json()["version"]
    for method, path, body, field in NUMBER_FIELDS:
        for number in NON_FINITE + OUT_OF_RANGE:
            response = api.request(method, path, content=body.replace("{x}", number),
                                   headers={"content-type": "application/json"})
            detail = refused(response, 422, field)
            if number in NON_FINITE and field != "steps":
                assert "finite" in detail or "valid" in detail, detail
            still_answers(api)
    assert api.get("/api/session").json()["version"] == version  # nothing changed


def test_refusals_name_the_bound(api):
    detail = refused(api.put("/api/guidance", json={"lam": 9.0}), 422, "lam")
    assert "3" in detail
    detail = refused(api.put("/api/guidance", content='{"lam": NaN}', headers={"content-type": "application/json"}),
                     422)
    assert "from 0.0 to 3.0" in detail
    assert "2147483647" in refused(api.post("/api/jobs", json={"kind": "imitation", "params": {
        "clips": [CLIP], "seed": 2**40}}), 422, "seed")


@pytest.mark.parametrize("method, path, body", WRONG_TYPES)
def test_wrong_types_are_refused(api, method, path, body):
    refused(api.request(method, path, json=body), 422)
    still_answers(api)


@pytest.mark.parametrize("method, path, body, status", UNKNOWN_NAMES)
def test_unknown_names(api, method, path, body, status):
    refused(api.request(method, path, json=body), status)


def test_malformed_bodies_and_methods(api):
    for content in (b"{", b"\xff\xfe", b"[1, 2", b'{"lam": 0.5}' * 1000):
        assert api.put("/api/guidance", content=content, headers={"content-type": "application/json"}).status_code in (
            400, 422)
        still_answers(api)
    response = api.delete("/api/control/mask")
    assert response.status_code == 405 and set(response.headers["allow"].split(", ")) == {"PATCH", "PUT"}
    response = api.post("/api/jobs/kinds")
    assert response.status_code == 405 and response.headers["allow"] == "GET, HEAD"
    refused(api.get("/api/session/events", params={"limit": 0}), 422, "limit")
    refused(api.get("/api/session/events", params={"limit": "many"}), 422, "limit")


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _clip(frames: int = 30, **override) -> bytes:
    from bfm.robot import G1, JOINT_NAMES_29, STAND_ROOT_HEIGHT

    joints = np.zeros((frames, 29))
    joints[:, G1.controlled_in_29] = G1.default_joint_pos
    arrays = {"fps": np.float64(30.0), "root_pos": np.tile([0.0, 0.0, STAND_ROOT_HEIGHT], (frames, 1)),
              "root_quat": np.tile([1.0, 0, 0, 0], (frames, 1)), "joint_pos": joints,
              "joint_names": np.array(JOINT_NAMES_29)}
    arrays.update(override)
    return _npz(**{k: v for k, v in arrays.items() if v is not None})


def _bad_uploads() -> list[tuple[str, bytes, int, str]]:
    from bfm.robot import G1, STAND_ROOT_HEIGHT

    far = np.zeros((30, 29))
    far[:, G1.controlled_in_29] = G1.default_joint_pos * 1000 + 5
    zero_bomb = io.BytesIO()
    with zipfile.ZipFile(zero_bomb, "w", zipfile.ZIP_DEFLATED) as archive:
        with archive.open("root_pos.npy", "w", force_zip64=True) as f:
            header = io.BytesIO()
            np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                          "shape": (40_000_000, 3)})
            f.write(header.getvalue())
            for _ in range(30):
                f.write(bytes(10 * 2**20))
    return [
        ("fps_empty.npz", _clip(fps=np.array([])), 422, "fps"),
        ("fps_text.npz", _clip(fps=np.str_("fast")), 422, "fps"),
        ("fps_object.npz", _npz(fps=np.array([{"a": 1}], dtype=object), root_pos=np.zeros((3, 3))), 422, "fps"),
        ("fps_zero.npz", _clip(fps=np.float64(0.0)), 422, "fps"),
        ("fps_tiny.npz", _clip(fps=np.float64(1e-9)), 422, "fps"),
        ("fps_huge.npz", _clip(fps=np.float64(1e12)), 422, "fps"),
        ("fps_nan.npz", _clip(fps=np.float64(np.nan)), 422, "fps"),
        ("long.npz", _clip(frames=100_000), 422, "frames"),
        ("far_joints.npz", _clip(joint_pos=far), 422, "joint_pos"),
        ("nan_root.npz", _clip(root_pos=np.full((30, 3), np.nan)), 422, "root_pos"),
        ("flying.npz", _clip(root_pos=np.tile([0.0, 0.0, 1e4], (30, 1))), 422, "root_pos"),
        ("bool_joints.npz", _clip(joint_pos=np.ones((30, 29), dtype=bool)), 422, "joint_pos"),
        ("names_numbers.npz", _clip(joint_names=np.arange(29)), 422, "joint_names"),
        ("fast.npz", _clip(joint_vel=np.full((30, 29), 1e6)), 422, "joint_vel"),
        ("one_frame.npz", _clip(frames=1), 422, "frames"),
        ("missing.npz", _clip(root_quat=None), 422, "root_quat"),
        ("short_quat.npz", _clip(root_quat=np.ones((30, 3)) * STAND_ROOT_HEIGHT), 422, "root_quat"),
        ("junk.npz", b"PK\x03\x04 this is not really a zip", 422, "npz"),
        ("empty.npz", b"", 422, "npz"),
        ("bomb.npz", zero_bomb.getvalue(), 422, "MB"),
        ("long.bvh", b"HIERARCHY\nROOT Hips\n{\n}\nMOTION\nFrames: 10000000\nFrame Time: 0.0333\n", 422, "frames"),
        ("slow.bvh", b"HIERARCHY\nROOT Hips\n{\n}\nMOTION\nFrames: 10\nFrame Time: 0\n", 422, "Frame Time"),
        ("...", _clip(), 422, "file name"),
    ]


def test_bad_uploads_are_refused_without_echo_or_leftovers(api, studio):
    before = sorted(p.name for p in (studio.state_dir / "clips").iterdir())
    for name, data, status, field in _bad_uploads():
        response = api.post("/api/clips", files={"file": (name, data)})
        detail = refused(response, status, field)
        assert len(response.content) < 2000, f"{name}: the refusal is {len(response.content)} bytes"
        assert "fast" not in detail or name != "fps_text.npz"
        still_answers(api)
    refused(api.post("/api/clips", files={"file": ("", b"\x00\x01secret" * 1000)}), 422)
    refused(api.post("/api/clips", files={"other": ("a.npz", _clip())}), 422, "file")
    refused(api.post("/api/clips", content=b"--x\r\n", headers={"content-type": "multipart/form-data; boundary=x"}),
            422)
    refused(api.post("/api/clips", files={"file": ("big.npz", bytes(21 * 2**20))}), 413)
    assert sorted(p.name for p in (studio.state_dir / "clips").iterdir()) == before
    assert [c["name"] for c in api.get("/api/clips").json()] == list(TEST_CLIPS)


def test_cross_site_and_rebound_requests_are_refused(api, studio):
    port = studio.api.rsplit(":", 1)[1]
    evil = {"origin": "http://evil.example"}
    refused(api.post("/api/session/pause", json={"paused": True}, headers=evil), 403)
    refused(api.post("/api/session/pause", json={"paused": True}, headers={"origin": "null"}), 403)
    refused(api.post("/api/clips", files={"file": ("x.npz", _clip())}, headers=evil), 403)
    refused(api.get("/api/session", headers={"host": f"evil.example:{port}"}), 403)
    refused(api.post("/api/jobs", json={"kind": "imitation", "params": {"clips": [CLIP]}},
                     headers={"host": f"rebound.example:{port}", "origin": f"http://rebound.example:{port}"}), 403)
    assert api.get("/api/session", headers={"host": f"localhost:{port}"}).status_code == 200
    same = {"origin": f"http://127.0.0.1:{port}"}
    assert api.post("/api/session/pause", json={"paused": False}, headers=same).status_code == 200
    assert api.get("/api/session").json()["paused"] is False


def test_docs_are_served_offline(api):
    page = api.get("/docs")
    assert page.status_code == 200 and "cdn." not in page.text and "https://" not in page.text
    for asset in re.findall(r'(?:src|href)="(/docs-static/[^"]+)"', page.text):
        assert api.get(asset).status_code == 200, asset
    schema = api.get("/openapi.json").json()
    body = schema["components"]["schemas"]["GuidanceRequest"]["properties"]["lam"]
    assert body["minimum"] == 0.0 and body["maximum"] == 3.0
    example = schema["components"]["schemas"]["RolloutRequest"]["examples"][0]
    assert example["clips"] == [CLIP]


def test_the_loop_still_runs_at_50_hz(api):
    api.post("/api/session/pause", json={"paused": False})
    api.post("/api/session/stats/clear")
    import time

    time.sleep(3.0)
    stats = api.get("/api/session/stats").json()
    assert stats["period_ms"]["n"] > 100 and 18.0 < stats["period_ms"]["p50"] < 22.0, stats


def test_a_token_guards_changes_off_loopback(tmp_path, assets):
    with StudioProcess(tmp_path / "state", "--checkpoint", "none", "--workers", "0", "--host", "0.0.0.0") as studio:
        token = next(line.split()[2] for line in studio.output if "access token:" in line)
        with studio.client() as api:
            assert api.get("/api/session").status_code == 200  # reading is open
            refused(api.post("/api/session/pause", json={"paused": True}), 401)
            refused(api.post("/api/session/pause", json={"paused": True},
                             headers={"authorization": "Bearer wrong"}), 401)
            refused(api.post("/api/clips", files={"file": ("x.npz", _clip())}), 401)
            ok = api.post("/api/session/pause", json={"paused": True}, headers={"authorization": f"Bearer {token}"})
            assert ok.status_code == 200 and ok.json()["paused"]
            assert token not in api.get("/api/info").text
            opened = api.get(f"/web/index.html?token={token}")
            assert opened.status_code == 303 and "HttpOnly" in opened.headers["set-cookie"]
            api.cookies.set("bfm_studio_token", token)
            assert api.post("/api/session/pause", json={"paused": False}).status_code == 200


def test_an_uncaught_exception_is_a_logged_500_with_an_id(caplog):
    import asyncio

    from fastapi import FastAPI

    from studio.routes import errors

    app = FastAPI()

    @app.get("/boom")
    def boom():
        raise RuntimeError("a bug")

    errors.install(app)
    app.add_middleware(errors.CatchAll)

    async def call():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as client:
            return await client.get("/boom"), await client.get("/openapi.json")

    response, after = asyncio.run(call())
    assert response.status_code == 500 and after.status_code == 200
    error_id = response.json()["error_id"]
    assert error_id in response.json()["detail"] and "a bug" not in response.text
    assert any(error_id in r.getMessage() for r in caplog.records)
