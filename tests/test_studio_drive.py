"""The drive page's logic in node (no browser): keys and gamepad sticks to a target command, the ramp
towards it, and the sending worker's clock: at 25 Hz, one request at a time, whatever the page does."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

WEB = Path(__file__).resolve().parents[1] / "studio_web"
pytestmark = pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")


def _node(script: str, timeout: float = 30.0) -> dict:
    run = subprocess.run(["node", "-e", script], capture_output=True, text=True, timeout=timeout, cwd=WEB)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_keys_and_sticks_set_a_target_and_the_command_ramps_to_it():
    out = _node("""
const d = require("./drive_logic.js");
const walk = d.targetFromKeys(new Set(["w", "q"])), fast = d.targetFromKeys(new Set(["w", "Shift"]));
const pad = d.targetFromPad({axes: [0.1, -1.0, 0.5, 0], buttons: []});
let c = d.ZERO; const ramped = [];
for (let k = 0; k < 25; k++) { c = d.ramp(c, walk, 1 / d.SEND_HZ, false); ramped.push(c.vx); }
let b = c; let ticks = 0;
while (b.vx > 0) { b = d.ramp(b, d.ZERO, 1 / d.SEND_HZ, true); ticks++; }
console.log(JSON.stringify({walk, fast, pad, ramped, brake_ticks: ticks}));
""")
    assert out["walk"] == {"vx": 0.5, "vy": 0, "yaw": 0.8} and out["fast"]["vx"] == 1.2
    assert out["pad"]["vx"] == pytest.approx(0.5) and out["pad"]["vy"] == 0 and out["pad"]["yaw"] < 0  # dead zone
    steps = [b - a for a, b in zip([0.0] + out["ramped"][:-1], out["ramped"], strict=True)]
    assert max(steps) <= 0.04 + 1e-9 and out["ramped"][-1] == pytest.approx(0.5)  # 1 m/s², no jump
    assert out["brake_ticks"] in (5, 6)  # Space: 0.5 m/s to rest in about 0.2 s, still a ramp


def test_the_worker_sends_at_25_hz_one_request_at_a_time():
    out = _node("""
const vm = require("vm"), fs = require("fs");
const calls = [], posted = []; let open = 0, most = 0;
const self = {postMessage: m => posted.push(m)};
const sandbox = {self, setInterval, Date, JSON, Math, console,
  importScripts: f => vm.runInContext(fs.readFileSync(f, "utf8"), sandbox),
  fetch: async (url, opts) => {
    open++; most = Math.max(most, open); calls.push({t: Date.now(), body: JSON.parse(opts.body)});
    await new Promise(r => setTimeout(r, 5)); open--;
    return {ok: true, json: async () => ({robot: {}})};
  }};
sandbox.setTimeout = setTimeout;
vm.createContext(sandbox);
vm.runInContext(fs.readFileSync("drive_worker.js", "utf8"), sandbox);
self.onmessage({data: {on: true, target: {vx: 0.5, vy: 0, yaw: 0}, braking: false}});
setTimeout(() => {
  const times = calls.map(c => c.t), last = calls[calls.length - 1].body;
  console.log(JSON.stringify({count: calls.length, most, last, first: calls[0].body.vx,
                              span: (times[times.length - 1] - times[0]) / 1000}));
  process.exit(0);
}, 2000);
""")
    rate = (out["count"] - 1) / out["span"]
    assert 20 <= rate <= 27, out  # SEND_HZ, measured on the worker's own clock
    assert out["most"] == 1  # never two requests at once
    assert out["first"] < 0.1 and out["last"] == {"enabled": True, "vx": 0.5, "vy": 0, "yaw_rate": 0}
