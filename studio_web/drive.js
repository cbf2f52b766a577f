// Steering the locomotion mode from the keyboard or a gamepad: what is pressed sets a target command,
// the command sent eases towards it (so a key press never jerks the robot), and it goes to the server
// at SEND_HZ over the REST API; each answer is the session, with the robot's measured motion.
const SEND_HZ = 25;
const GAITS = {walk: {vx: 0.5, vy: 0.3, yaw: 0.8}, fast: {vx: 1.2, vy: 0.5, yaw: 1.2}};
const ACCEL = {vx: 1.0, vy: 1.0, yaw: 2.0};  // per second: 0 to a walk in half a second
const BRAKE = 2.5;  // Space: ramps down this many times faster, still without a jump
const DEADZONE = 0.15;

function targetFromKeys(keys) {
  const gait = GAITS[keys.has("Shift") ? "fast" : "walk"];
  const axis = (plus, minus) => (keys.has(plus) ? 1 : 0) - (keys.has(minus) ? 1 : 0);
  return {vx: gait.vx * axis("w", "s"), vy: gait.vy * axis("a", "d"), yaw: gait.yaw * axis("q", "e")};
}

function targetFromPad(pad) {
  // Standard mapping: left stick axes 0 (right +) and 1 (down +), right stick axis 2; right trigger = fast.
  const dz = v => (Math.abs(v) < DEADZONE ? 0 : (v - Math.sign(v) * DEADZONE) / (1 - DEADZONE));
  const fast = pad.buttons[7] && pad.buttons[7].value > 0.5;
  const gait = GAITS[fast ? "fast" : "walk"];
  return {vx: -gait.vx * dz(pad.axes[1] || 0), vy: -gait.vy * dz(pad.axes[0] || 0), yaw: -gait.yaw * dz(pad.axes[2] || 0)};
}

// One step of the ramp: each component moves towards its target by at most ACCEL * dt (times BRAKE).
function ramp(current, target, dt, braking) {
  const out = {};
  for (const k of ["vx", "vy", "yaw"]) {
    const step = ACCEL[k] * dt * (braking ? BRAKE : 1);
    out[k] = current[k] + Math.max(-step, Math.min(step, target[k] - current[k]));
  }
  return out;
}

const drive = {
  on: false, keys: new Set(), braking: false, command: {vx: 0, vy: 0, yaw: 0}, target: {vx: 0, vy: 0, yaw: 0},
  sent: [], session: null, source: "keyboard", inFlight: false,
};
window.drive = drive;  // read by the browser test

const KEYS = {w: "w", a: "a", s: "s", d: "d", q: "q", e: "e", W: "w", A: "a", S: "s", D: "d", Q: "q", E: "e"};
window.addEventListener("keydown", ev => {
  if (ev.target.tagName === "INPUT") return;
  if (ev.key === " ") { drive.braking = true; drive.keys.clear(); ev.preventDefault(); return; }
  if (ev.key === "Shift") drive.keys.add("Shift");
  if (KEYS[ev.key]) { drive.keys.add(KEYS[ev.key]); drive.braking = false; ev.preventDefault(); }
});
window.addEventListener("keyup", ev => {
  if (ev.key === "Shift") drive.keys.delete("Shift");
  if (KEYS[ev.key]) drive.keys.delete(KEYS[ev.key]);
});
window.addEventListener("blur", () => drive.keys.clear());  // a key released elsewhere must not stick

function currentTarget() {
  const pad = (navigator.getGamepads ? [...navigator.getGamepads()] : []).find(p => p && p.connected);
  if (pad) {
    const t = targetFromPad(pad);
    if (t.vx || t.vy || t.yaw) { drive.source = `gamepad (${pad.id.slice(0, 30)})`; return t; }
  }
  drive.source = "keyboard";
  return targetFromKeys(drive.keys);
}

async function send() {
  if (drive.inFlight) return;  // never pile requests up behind a slow answer
  drive.inFlight = true;
  const c = drive.command;
  try {
    drive.session = await api("/api/goals/velocity", {method: "PUT", body: JSON.stringify(
      {enabled: true, vx: round(c.vx), vy: round(c.vy), yaw_rate: round(c.yaw)})});
    drive.sent.push(performance.now());
  } catch (e) {
    const el = document.getElementById("error");
    el.hidden = false;
    el.textContent = e.message;
  } finally {
    drive.inFlight = false;
  }
}

const round = v => Math.round(v * 1000) / 1000;
function show(id, text) { document.getElementById(id).textContent = text; }

let last = performance.now();
setInterval(() => {
  const now = performance.now();
  const dt = Math.min(0.2, (now - last) / 1000);
  last = now;
  if (!drive.on) return;
  drive.target = drive.braking ? {vx: 0, vy: 0, yaw: 0} : currentTarget();
  drive.command = ramp(drive.command, drive.target, dt, drive.braking);
  if (drive.braking && !drive.command.vx && !drive.command.vy && !drive.command.yaw) drive.braking = false;
  send();
  drive.sent = drive.sent.filter(t => now - t < 1000);
  const c = drive.command, t = drive.target, s = drive.session;
  show("target", `vx ${t.vx.toFixed(2)}  vy ${t.vy.toFixed(2)}  yaw ${t.yaw.toFixed(2)}`);
  show("command", `vx ${c.vx.toFixed(2)}  vy ${c.vy.toFixed(2)}  yaw ${c.yaw.toFixed(2)}`);
  show("rate", `${drive.sent.length} commands/s · ${drive.source}${drive.braking ? " · stopping" : ""}`);
  if (s) {
    const r = s.robot;
    show("measured", `vx ${r.vx.toFixed(2)}  vy ${r.vy.toFixed(2)}  yaw ${r.yaw_rate.toFixed(2)} · speed ${r.speed.toFixed(2)} m/s`);
    show("state", `${s.policy.label} · mode ${s.mode_label} · ${s.on_clip ? "clip " + s.clip : "no clip underneath"}` +
                  ` · falls ${s.falls}` + (s.recording ? ` · recording ${s.recording.seconds.toFixed(1)} s` : ""));
  }
}, 1000 / SEND_HZ);
