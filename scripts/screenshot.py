"""The README's screenshot: the studio in chromium with the shipped BFM loaded, tracking a clip, the robot
upright beside its translucent reference.

    python scripts/screenshot.py [--clip walk_forward_loop_002__A022] [--output docs/screenshot.png]
        [--seconds 6]

The studio starts as `./run-studio` does on a fresh clone, so it loads `checkpoints/bfm/bfm.pt`.

Refuses to write the picture when the model is not loaded or the robot is down at the moment it is taken.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import tyro

from studio.testing import StudioProcess, wait_for

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking"]


def main(clip: str = "walk_forward_loop_002__A022", output: Path = Path("docs/screenshot.png"),
         seconds: float = 6.0) -> int:
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as state, StudioProcess(
            Path(state), "--lite-render", clips=(clip,), viewer=True,
    ) as studio, studio.client() as api, sync_playwright() as p:
        session = wait_for(lambda: (s := api.get("/api/session").json())["policy"]["kind"] == "bfm" and s, 120,
                           what="the BFM loaded")
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1120, "height": 720})
        page.set_default_timeout(120_000)
        page.goto(studio.urls["viewer"])
        page.get_by_text(session["policy"]["label"]).first.wait_for()
        api.post("/api/session/reset", json={"clip": clip, "t": 0.0})
        falls = api.get("/api/session").json()["falls"]
        time.sleep(seconds)
        for close in page.locator(".mantine-Notification-closeButton").all():
            close.click()
        page.get_by_role("button", name="Look at the robot").click()
        page.wait_for_timeout(1500)
        state_now = api.get("/api/session").json()
        if state_now["falls"] > falls:
            raise SystemExit(f"the robot fell {state_now['falls'] - falls} time(s) before the picture: nothing written")
        output.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(output))
        browser.close()
    print(f"wrote {output}: {session['policy']['label']} on {clip}, no fall")
    return 0


if __name__ == "__main__":
    raise SystemExit(tyro.cli(main))
