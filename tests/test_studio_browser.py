"""The studio in a real browser (Debian's chromium through playwright): the viser page says there is no
checkpoint, a mask toggle, the λ slider and a dragged VR gizmo each reach the session (checked through
the API), the web pages show the session, a job's live log and an evaluation table; the screenshot of
the 3D studio goes to docs/screenshot.png for the README."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from studio.testing import StudioProcess, wait_for

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "screenshot.png"

pytestmark = pytest.mark.skipif(shutil.which(CHROMIUM) is None and not Path(CHROMIUM).exists(),
                                reason="Debian chromium is not installed (scripts/setup.sh installs it as root)")


@pytest.fixture(scope="module")
def studio(tmp_path_factory, assets):
    flags = ("--checkpoint", "none", "--paused", "--mesh-faces", "800", "--lite-render")
    with StudioProcess(tmp_path_factory.mktemp("state"), *flags, viewer=True,
                       checkpoints=tmp_path_factory.mktemp("empty")) as proc:
        yield proc


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield chromium
        chromium.close()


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
        SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SCREENSHOT))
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
