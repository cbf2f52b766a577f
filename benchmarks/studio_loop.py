"""Does the studio hold real time? Tick time of the 50 Hz loop and change-to-action latency, measured on a
real ``bfm-studio`` process with a browser connected to its 3D view, while mask and goal changes arrive
through the REST API.

    .venv/bin/python benchmarks/studio_loop.py [--seconds 30] [--no-browser] [--model untrained-bfm|none|auto]
        [--uploads N] [--upload-frames F] [--page viewer|drive]

- tick time: compute of one control step (policy or BFM with blend and λ, physics, checks, metrics),
  from the session's own timer; goal p99 < 20 ms.
- change to action: from a command changing the session (mask, VR target, velocity) to the first action
  computed with it, in ms and in ticks (goal: the next tick, i.e. 1).
- request time: the HTTP round trip of those commands, seen by this client.
- with ``--page drive``: the browser is on the drive page (the 3D view embedded) holding W, then W and Q,
  so that velocity commands arrive at 25 Hz beside the random changes.
- with ``--uploads N``: N clip uploads (a fetched clip repeated to ``--upload-frames`` frames) spread over
  the window, each prepared off the loop while the robot runs; their answer times are reported too.
``--model untrained-bfm`` (the default) writes a freshly initialised BFM so that the measured path is the
BFM's (three prior passes with blend and λ on), whatever checkpoint the repository has.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from studio.testing import StudioProcess  # noqa: E402

CHROMIUM = "/usr/bin/chromium"


def untrained_bfm(folder: Path) -> Path:
    from bfm.foundation.config import BFMTrainConfig
    from bfm.foundation.cvae import BFMCVAE
    from bfm.foundation.policy import BFMPolicy
    from bfm.robot import G1
    from bfm.sim import observations as obs

    cfg = BFMTrainConfig()
    nb, nj = len(G1.tracked_bodies), G1.num_joints
    privileged = obs.privileged_proprio_dim(nb, nj) + obs.privileged_goal_dim(nb, nj)
    model = BFMCVAE(cfg.env.history_length * obs.real_proprio_frame_dim(nj), privileged, nj, cfg.cvae)
    return BFMPolicy(model, cfg).save(folder / "bfm" / "untrained.pt")


def upload_file(frames: int) -> bytes:
    """A fetched clip repeated end to end to ``frames`` frames, as an npz upload."""
    import io

    from bfm.motion.clip import load_clip
    from bfm.motion.library import split_paths

    clip = load_clip(next(p for p in split_paths("all") if p.stem.startswith("walk_forward")))
    reps = -(-frames // clip.num_frames)
    fields = ("root_pos", "root_quat", "joint_pos", "joint_vel", "root_lin_vel", "root_ang_vel")
    arrays = {k: np.concatenate([getattr(clip, k)] * reps)[:frames] for k in fields}
    for k in range(1, reps):  # each repeat carries on from where the last ended
        stride = clip.root_pos[-1, :2] - clip.root_pos[0, :2]
        arrays["root_pos"][k * clip.num_frames:(k + 1) * clip.num_frames, :2] += k * stride
    buffer = io.BytesIO()
    np.savez_compressed(buffer, fps=np.float64(clip.fps), **arrays)
    return buffer.getvalue()


def _upload_all(api, count: int, frames: int, seconds: float, times: list) -> None:
    data = upload_file(frames)
    for k in range(count):
        t0 = time.perf_counter()
        response = api.post("/api/clips", files={"file": (f"bench_upload_{k}.npz", data)}, timeout=300.0)
        times.append({"status": response.status_code, "s": round(time.perf_counter() - t0, 3)})
        time.sleep(max(0.0, seconds / max(count, 1) - (time.perf_counter() - t0)))


def open_browser(urls: dict, page_kind: str = "viewer"):
    from playwright.sync_api import sync_playwright

    p = sync_playwright().start()
    browser = p.chromium.launch(executable_path=CHROMIUM, args=[
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"])
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    if page_kind == "drive":
        page.goto(urls["pages"] + "web/drive.html")
        page.frame_locator("#viewer").get_by_text("Model:").first.wait_for(timeout=90_000)
        page.get_by_role("button", name="Start driving").click()
        page.locator("body").click(position={"x": 1200, "y": 780})
        page.keyboard.down("w")
    else:
        page.goto(urls["viewer"])
        page.get_by_text("Model:").first.wait_for(timeout=90_000)
    return p, browser, page


def main(seconds: float = 30.0, no_browser: bool = False,
         model: Literal["untrained-bfm", "none", "auto"] = "untrained-bfm", mesh_faces: int = 1500,
         lite_render: bool = False, changes_per_s: float = 4.0, uploads: int = 0, upload_frames: int = 455,
         page: Literal["viewer", "drive"] = "viewer",
         output: Path = Path("runs/benchmarks/studio_loop.json")) -> int:
    """The studio's tick time and change-to-action latency, with a browser connected and controls changing.

    Args:
        seconds: How long to measure.
        no_browser: Measure without a headless browser on the 3D view.
        model: The model the studio runs: an untrained BFM, none, or what it finds.
        mesh_faces: Triangles per body in the 3D view.
        lite_render: The studio's --lite-render (no shadows, no IBL).
        changes_per_s: Mean rate of random control changes through the API.
        uploads: Clip uploads spread over the window (0: none).
        upload_frames: Frames of each uploaded clip.
        page: The browser's page: the 3D view, or the drive page steering the robot.
        output: Where the JSON result goes.
    """

    work = Path(tempfile.mkdtemp(prefix="studio-bench-"))
    extra, checkpoints = ["--mesh-faces", str(mesh_faces)] + (["--lite-render"] if lite_render else []), None
    if model == "untrained-bfm":
        checkpoints = work / "checkpoints"
        untrained_bfm(checkpoints)
    elif model == "none":
        extra += ["--checkpoint", "none"]
    browser_on = not no_browser and Path(CHROMIUM).exists()
    pw = browser = tab = None
    with StudioProcess(work / "state", *extra, viewer=True, checkpoints=checkpoints, clips=None) as studio, \
            studio.client() as api:
        if browser_on:
            pw, browser, tab = open_browser(studio.urls, page)
        api.put("/api/blend", json={"enabled": model != "none", "alpha": 0.5})
        api.put("/api/guidance", json={"lam": 0.5})
        time.sleep(2.0)
        api.post("/api/session/stats/clear")
        rng = random.Random(0)
        names = [e["name"] for e in api.get("/api/interface").json()["elements"]]
        request_ms, start, upload_times, changes = [], time.time(), [], 0
        uploader = None
        if uploads:
            import threading

            uploader = threading.Thread(target=_upload_all, args=(studio.client(), uploads, upload_frames, seconds,
                                                                  upload_times), daemon=True)
            uploader.start()
        while time.time() - start < seconds:
            kind = rng.choice(("mask", "vr", "velocity"))
            changes += 1
            t0 = time.perf_counter()
            if kind == "mask":
                api.patch("/api/control/mask", json={"changes": {rng.choice(names): rng.random() < 0.5}})
            elif kind == "vr":
                api.put("/api/goals/vr", json={"enabled": True, "head": [rng.uniform(-1, 1), rng.uniform(-1, 1), 1.1]})
            elif tab is None or page != "drive":
                api.put("/api/goals/velocity", json={"enabled": True, "vx": rng.uniform(-1, 1)})
            else:  # the drive page sends the velocity: turn now and then as well (a key press, not a request)
                (tab.keyboard.down if rng.random() < 0.5 else tab.keyboard.up)("q")
                t0 = None
            if t0 is not None:
                request_ms.append((time.perf_counter() - t0) * 1000.0)
            time.sleep(rng.expovariate(changes_per_s))
        if uploader is not None:
            uploader.join()
        stats = api.get("/api/session/stats").json()
        drive_rate = tab.evaluate("window.drive.rate") if tab is not None and page == "drive" else None
        label = api.get("/api/session").json()["policy"]["label"]
        if browser is not None:
            browser.close()
            pw.stop()
    shutil.rmtree(work, ignore_errors=True)

    result = {"seconds": seconds, "browser": browser_on, "page": page if browser_on else None,
              "drive_commands_per_s": drive_rate, "lite_render": lite_render,
              "load_average": os.getloadavg()[0], "model": label, "changes": changes,
              **{k: stats[k] for k in ("tick_ms", "tick_cpu_ms", "period_ms", "overruns", "scheduling")},
              "change_to_action_ms": stats["change_to_action_ms"],
              "change_to_action_ticks": stats["change_to_action_ticks"],
              "request_ms": {"p50": round(float(np.percentile(request_ms, 50)), 2),
                             "p99": round(float(np.percentile(request_ms, 99)), 2)},
              "uploads": upload_times, "upload_frames": upload_frames if uploads else 0}
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(result, indent=2))
    t, c = result["tick_ms"], result["change_to_action_ms"]
    print(f"studio loop, {seconds:.0f} s, model {label}, browser {page if browser_on else 'off'}"
          f"{' (lite render)' if lite_render else ''}, load average {os.getloadavg()[0]:.1f}")
    print(f"  tick time         p50 {t['p50']:.2f} ms   p99 {t['p99']:.2f} ms   max {t['max']:.2f} ms   "
          f"({t['n']} ticks; goal p99 < 20 ms: {'met' if t['p99'] < 20 else 'NOT met'})")
    print(f"  tick CPU time     p50 {result['tick_cpu_ms']['p50']:.2f} ms   p99 {result['tick_cpu_ms']['p99']:.2f} ms "
          "(the loop thread's own CPU; the rest of the tick time is waiting for a core or the GIL)")
    print(f"  tick period       p50 {result['period_ms']['p50']:.2f} ms   p99 {result['period_ms']['p99']:.2f} ms   "
          f"overruns {result['overruns']}")
    print(f"  change -> action  p50 {c['p50']:.2f} ms   p99 {c['p99']:.2f} ms   ({c['n']} changes); "
          f"ticks: max {result['change_to_action_ticks']['max']} (goal: the next tick, 1)")
    print(f"  API request       p50 {result['request_ms']['p50']:.2f} ms   p99 {result['request_ms']['p99']:.2f} ms")
    print(f"  loop scheduling   {stats['scheduling']}")
    if drive_rate is not None:
        print(f"  drive page        {drive_rate} velocity commands in the last second")
    if upload_times:
        print(f"  uploads           {len(upload_times)} of {upload_frames} frames: answered in "
              + ", ".join(f"{u['s']:.1f} s ({u['status']})" for u in upload_times))
    print(f"  written to {output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(tyro.cli(main))
