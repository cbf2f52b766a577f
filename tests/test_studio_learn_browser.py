"""The animator's path in a real browser (Debian's chromium through playwright), on the learn page: a short
clip uploaded, tracked by the BFM beside its reference, a residual job learning it on the frozen BFM (a
tiny budget), the finished policy listed for that clip, and the clip performed with it: the session then
runs that residual policy on that clip."""

from __future__ import annotations

import pytest
from conftest import needs_chromium, synthetic_clip

from studio.testing import TEST_CLIPS, StudioProcess, save_untrained_bfm, wait_for

CLIP = "short_sway"

pytestmark = needs_chromium


@pytest.fixture(scope="module")
def studio(tmp_path_factory, assets):
    checkpoints = tmp_path_factory.mktemp("checkpoints")
    save_untrained_bfm(checkpoints / "bfm" / "bfm.pt")  # loaded at start: the BFM the residual builds on
    flags = ("--mesh-faces", "800", "--lite-render")
    with StudioProcess(tmp_path_factory.mktemp("state"), *flags, viewer=True, clips=TEST_CLIPS[:1],
                       checkpoints=checkpoints) as proc:
        yield proc
        print("\n".join(proc.output[-40:]))  # shown when the test failed


def test_upload_learn_and_perform_a_clip(studio, browser, tmp_path):
    upload = synthetic_clip(CLIP, seconds=2.0).save(tmp_path / f"{CLIP}.npz")
    with studio.client() as api:
        assert api.get("/api/session").json()["policy"]["kind"] == "bfm"
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(studio.urls["pages"] + "web/learn.html")

        # Upload: the clip joins the library and the BFM tracks it from its start, beside its reference.
        page.locator("#file").set_input_files(str(upload))
        page.get_by_role("button", name="Upload").click()
        page.locator("#upload-result").get_by_text(f"added {CLIP}").wait_for()
        state = wait_for(lambda: (s := api.get("/api/session").json())["clip"] == CLIP and s, 20, what="the clip")
        assert state["mode"] == "tracking" and state["on_clip"] and not state["paused"]
        assert state["policy"]["kind"] == "bfm"
        assert page.locator("#viewer").get_attribute("src") == studio.urls["viewer"]
        assert page.locator("#no-policy").is_visible()  # nothing learned for it yet

        # Learn it: a residual job on this clip with a tiny budget, followed on the page until it ends.
        page.locator("#iterations").fill("2")
        page.locator("#worlds").fill("4")
        page.get_by_role("button", name="Learn it").click()
        page.locator("#job-status").get_by_text("succeeded").wait_for(timeout=300_000)
        job = next(j for j in api.get("/api/jobs").json() if j["kind"] == "residual")
        assert job["status"] == "succeeded" and job["params"]["clips"] == [CLIP]
        assert job["params"]["iterations"] == 2 and job["params"]["num_envs"] == 4
        assert job["params"]["bfm_checkpoint"].endswith("bfm/bfm.pt")

        # The policy is listed for the clip; performing with it runs BFM + residual on the clip.
        policy = f"job/{job['id']}"
        row = page.locator(f'#learned tr[data-id="{policy}"]')
        row.wait_for(timeout=20_000)
        assert [p["id"] for p in api.get(f"/api/clips/{CLIP}/residuals").json()] == [policy]
        ticks = api.get("/api/session").json()["ticks"]
        row.get_by_role("button", name="Perform").click()
        page.locator("#model").get_by_text(f"learned {CLIP}").wait_for(timeout=20_000)
        state = wait_for(lambda: (s := api.get("/api/session").json())["policy"]["kind"] == "residual" and s, 20,
                         what="the residual policy loaded")
        assert state["policy"]["path"] == job["result"]["checkpoint"] and state["policy"]["clips"] == [CLIP]
        assert state["clip"] == CLIP and not state["paused"]
        assert any(e["kind"] == "checkpoint" and f"performing '{CLIP}'" in e["message"]
                   for e in api.get("/api/session/events?limit=200").json())
        wait_for(lambda: api.get("/api/session").json()["ticks"] > ticks + 25, 20, what="the loop running it")
        assert api.get(f"/api/clips/{CLIP}/residuals").json()[0]["loaded"]
        page.locator("#learned").get_by_text("(loaded)").wait_for(timeout=20_000)
        page.close()
