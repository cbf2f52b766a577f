"""The studio in a real browser (Debian's chromium through playwright): the viser page says there is no
checkpoint, a mask toggle, the λ slider and a dragged VR gizmo each reach the session (checked through
the API), the web pages show the session, a job's live log and an evaluation table; a screenshot of
the 3D studio is taken. Then, on a running studio: the follow camera
keeps the robot in the middle half of the view for 20 s and the status never moves the tabs; the drive
page's keyboard ramps the velocity command, sent at 20 Hz or more; a 10 s recording downloads as npz,
CSV and BVH."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from conftest import needs_chromium

from studio.testing import StudioProcess, wait_for

pytestmark = needs_chromium


@pytest.fixture(scope="module")
def studio(tmp_path_factory, assets):
    flags = ("--checkpoint", "none", "--paused", "--mesh-faces", "800", "--lite-render")
    with StudioProcess(tmp_path_factory.mktemp("state"), *flags, viewer=True,
                       checkpoints=tmp_path_factory.mktemp("empty")) as proc:
        yield proc


def _topmost_gizmo_arrow(png: Path, panel_x: int) -> tuple[int, int]:
    """Screen point on the highest blue (z) gizmo arrow: the head target, raised above the robot."""
    from PIL import Image

    rgb = np.asarray(Image.open(png).convert("RGB")).astype(int)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    blue = (b > 200) & (r < 90) & (g > 90) & (g < 170)
    blue[:, panel_x:] = False  # not the control panel
    ys, xs = np.nonzero(blue)
    assert len(ys) > 20, "no transform gizmo drawn"
    top = ys.min()
    near = ys < top + 6
    return int(xs[near].mean()), int(ys[near].mean()) + 3


def test_studio_in_a_browser(studio, browser, tmp_path):
    t0 = time.time()

    def mark(what: str) -> None:  # where the time goes, with -s
        print(f"{time.time() - t0:6.1f} s  {what}", flush=True)

    with studio.client() as api:
        api.post("/api/jobs", json={"kind": "imitation",
                                    "params": {"clips": ["walk_forward_loop_002__A022"], "steps": 5, "batch": 4}})
        api.post("/api/rollouts", json={"clips": ["walk_forward_loop_002__A022"], "seconds": 0.2, "save": True})
        # Set-up through the API: VR mode, head target raised so that its gizmo stands clear of the robot.
        api.put("/api/control/mode", json={"mode": "vr"})
        api.put("/api/control/mask", json={"elements": ["root", "keypoints", "joints"]})
        head = api.get("/api/session").json()["vr"]["targets"]["head"]
        api.put("/api/goals/vr", json={"enabled": True, "head": [head[0], head[1], head[2] + 0.7]})

        page = browser.new_page(viewport={"width": 1120, "height": 720})
        page.goto(studio.urls["viewer"])
        page.get_by_text("no checkpoint loaded").first.wait_for(timeout=90_000)

        mark('# A mask bit toggled')
        # A mask bit toggled in the panel reaches the session.
        page.get_by_role("tab", name="Control").click()
        page.get_by_label("pos.x").click()
        wait_for(lambda: "root.pos.x" not in api.get("/api/session").json()["mask"], 20, what="mask bit off")
        assert api.get("/api/session").json()["mode"] == "custom"

        mark('# The λ slider')
        # The λ slider, moved with the keyboard on its thumb (0.05 a step).
        page.get_by_role("tab", name="Blend").click()
        page.get_by_text("λ (modulation)").wait_for()
        thumb = page.get_by_role("slider").nth(1)
        thumb.focus()
        for _ in range(4):
            thumb.press("ArrowRight")
        wait_for(lambda: abs(api.get("/api/session").json()["lambda"]["value"] - 0.2) < 1e-6, 20, what="λ = 0.2")
        page.get_by_text("take effect once a BFM is loaded").first.wait_for()

        mark('# A VR gizmo dragged')
        # A VR gizmo dragged upwards moves the head target up.
        page.wait_for_timeout(2000)  # the view pushes the gizmo poses a few times a second
        shot = tmp_path / "before.png"
        page.screenshot(path=str(shot))
        x, y = _topmost_gizmo_arrow(shot, panel_x=760)
        z_before = api.get("/api/session").json()["vr"]["targets"]["head"][2]
        page.mouse.move(x, y)
        page.mouse.down()
        for k in range(10):
            page.mouse.move(x, y - 6 * (k + 1))
            page.wait_for_timeout(50)
        page.mouse.up()
        wait_for(lambda: api.get("/api/session").json()["vr"]["targets"]["head"][2] > z_before + 0.05, 20,
                 what="head target raised by the drag")
        api.post("/api/session/step", json={"steps": 15})  # the robot a little behind its translucent reference
        for close in page.locator(".mantine-Notification-closeButton").all():
            close.click()
        page.get_by_role("tab", name="Play").click()
        page.get_by_role("button", name="Look at the robot").click()  # a drag may have turned the camera
        page.get_by_role("tab", name="Blend").click()
        page.wait_for_timeout(1500)
        page.screenshot(path=str(tmp_path / "studio.png"))  # the README's is scripts/screenshot.py's
        page.close()

        mark('# The web pages beside')
        # The web pages beside the 3D view.
        page = browser.new_page()
        page.goto(studio.urls["pages"])
        page.locator("#notice").get_by_text("no checkpoint loaded").wait_for(timeout=20_000)
        assert page.locator("#viewer-link").get_attribute("href") == studio.urls["viewer"]
        mark('page.goto(studio.urls["pages"]')
        page.goto(studio.urls["pages"] + "web/jobs.html")
        row = page.locator("#jobs tbody tr").first
        row.wait_for(timeout=20_000)
        row.click()
        page.locator("#log").get_by_text("registered imitation checkpoint").wait_for(timeout=90_000)
        page.locator("#detail-status").get_by_text("succeeded").wait_for(timeout=30_000)
        mark('page.goto(studio.urls["pages"]')
        page.goto(studio.urls["pages"] + "web/eval.html")
        page.locator("#tables table").first.wait_for(timeout=20_000)
        assert "mpkpe_mm" in page.locator("#tables").inner_text()
        page.close()


@pytest.fixture(scope="module")
def running_studio(tmp_path_factory, assets):
    flags = ("--checkpoint", "none", "--mesh-faces", "800", "--lite-render", "--clip", "walk_forward_loop_002__A022")
    with StudioProcess(tmp_path_factory.mktemp("running"), *flags, viewer=True,
                       checkpoints=tmp_path_factory.mktemp("none")) as proc:
        yield proc


def _screen(camera, point) -> np.ndarray:
    """Normalised screen coordinates (-1..1) of a world point through a browser's camera as viser reports
    it (position, look-at, vertical field of view, aspect; z up)."""
    position, look_at = np.asarray(camera.position, float), np.asarray(camera.look_at, float)
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = np.asarray(point, float) - position
    half = np.tan(camera.fov / 2.0)
    return np.array([rel @ right / (rel @ forward) / (half * camera.aspect), rel @ up / (rel @ forward) / half])


def test_follow_camera_keeps_the_robot_in_the_middle_half(browser, tmp_path, assets):
    """A studio view in this process, so the browser's camera (as its client reports it) and the robot's
    place can be read side by side over 20 s of the walking clip (with no model the robot is reset onto
    the clip as it falls, so it moves along the clip's path); the status never moves the tabs."""
    import viser

    from studio.jobs import JobManager
    from studio.session import Session, SessionConfig, load_library
    from studio.view import StudioView

    clip = "walk_forward_loop_002__A022"
    session = Session(SessionConfig(clip=clip), library=load_library((clip,)))
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    view = StudioView(server, session, JobManager(tmp_path / "state", max_workers=0), None, 800, True)
    session.start()
    view.start()
    page = browser.new_page(viewport={"width": 1120, "height": 720})
    try:
        page.goto(f"http://127.0.0.1:{server.get_port()}")
        page.get_by_text("no checkpoint loaded").first.wait_for(timeout=90_000)
        page.wait_for_timeout(2000)
        client = next(iter(server.get_clients().values()))
        screen, tab_y, start = [], set(), time.time()
        while time.time() - start < 20.0:
            screen.append(_screen(client.camera, session.render_state()["robot_qpos"][:3]))
            tab_y.add(round(page.get_by_role("tab", name="Play").bounding_box()["y"]))
            page.wait_for_timeout(400)
        screen = np.array(screen)
        print(f"robot on screen over 20 s: x {screen[:, 0].min():.2f}..{screen[:, 0].max():.2f}, "
              f"y {screen[:, 1].min():.2f}..{screen[:, 1].max():.2f}; falls {session.falls}; tab y {tab_y}")
        assert np.abs(screen).max() < 0.5, screen  # inside the middle half of the view, both ways
        assert session.falls > 0 or abs(session.env.backend.qpos[0, 0]) > 1.0  # it did move
        assert len(tab_y) == 1, tab_y  # the status panel keeps its height
    finally:
        page.close()
        view.stop()
        session.stop()
        server.stop()


def test_drive_page_and_recording(running_studio, browser, tmp_path):
    studio = running_studio
    with studio.client() as api:
        # The drive page: W held for 3 s ramps the command up while commands keep flowing; Space ramps it down.
        page = browser.new_page(viewport={"width": 1280, "height": 760})
        page.goto(studio.urls["pages"] + "web/drive.html")
        page.get_by_role("button", name="Start driving").click()
        wait_for(lambda: api.get("/api/session").json()["mode"] == "locomotion", 20, what="locomotion mode")
        page.locator("body").click(position={"x": 1100, "y": 700})  # the page, not the 3D view, has the focus
        page.keyboard.down("w")
        page.wait_for_timeout(250)
        early = api.get("/api/session").json()["velocity"]["vx"]
        page.wait_for_timeout(2750)
        held = api.get("/api/session").json()
        rate = page.evaluate("window.drive.rate")
        measured = page.locator("#measured").inner_text()
        page.keyboard.up("w")
        print("drive: vx after 0.25 s", early, "after 3 s", held["velocity"]["vx"], "rate", rate, "measured", measured)
        assert 0.02 < early < 0.49 and held["velocity"]["vx"] == pytest.approx(0.5, abs=0.01)  # ramped
        assert held["velocity"]["enabled"] and not held["on_clip"]
        # commands keep flowing; their rate on a page rendering its 3D view in software is the machine's, so
        # the 20 Hz of the sender is checked without a browser (tests/test_studio_drive.py) and measured
        # with one by benchmarks/studio_loop.py --page drive, never timed here
        assert rate >= 5, rate
        assert measured.startswith("vx ") and "speed" in measured
        page.keyboard.press("Space")
        wait_for(lambda: api.get("/api/session").json()["velocity"]["vx"] == 0.0, 10, what="stopped")

        # Recording 10 s from the drive page, downloaded as npz and CSV.
        before_start = time.monotonic()
        page.get_by_role("button", name="Start recording").click()
        page.wait_for_timeout(10_000)
        page.get_by_role("button", name="Stop and keep").click()
        between_clicks = time.monotonic() - before_start  # 10 s and the clicks' own time, the machine's
        link = page.locator("#recordings a", has_text="npz").first
        link.wait_for(timeout=20_000)
        with page.expect_download() as download:
            link.click()
        npz = tmp_path / "take.npz"
        download.value.save_as(npz)
        with page.expect_download() as download:
            page.locator("#recordings a", has_text="csv").first.click()
        csv = tmp_path / "take.csv"
        download.value.save_as(csv)
        with page.expect_download() as download:
            page.locator("#recordings a", has_text="bvh").first.click()
        bvh = tmp_path / "take.bvh"
        download.value.save_as(bvh)
        from bfm.motion.bvh_export import clip_from_bvh
        from bfm.motion.clip import load_clip
        from bfm.retarget.bvh import parse_bvh

        clip = load_clip(npz)
        # the take covers the time between the clicks (the loop runs in real time), no more
        assert 9.0 <= clip.duration <= between_clicks + 0.5 and clip.fps == 50.0, (clip.duration, between_clicks)
        assert len(csv.read_text().splitlines()) == clip.num_frames + 1
        assert np.abs(clip_from_bvh(parse_bvh(bvh)).joint_pos - clip.joint_pos).max() < 1e-5
        page.close()
