// Steering the locomotion mode from the keyboard or a gamepad. This page turns what is pressed into a
// target command and hands it to drive_worker.js, which eases the command towards it (so a key press never
// jerks the robot) and sends it at SEND_HZ over the REST API; each answer is the session, with the
// robot's measured motion, shown here.
const drive = {on: false, keys: new Set(), braking: false, target: ZERO, command: ZERO, rate: 0, session: null,
               source: "keyboard"};
window.drive = drive;  // read by the browser test
const sender = new Worker("drive_worker.js");

function post(extra = {}) {
  sender.postMessage({on: drive.on, target: drive.target, braking: drive.braking, ...extra});
}

function start() { drive.on = true; drive.braking = false; post({reset: true}); }
function stop() { drive.on = false; post(); }

const KEYS = {w: "w", a: "a", s: "s", d: "d", q: "q", e: "e", W: "w", A: "a", S: "s", D: "d", Q: "q", E: "e"};
function retarget() {
  const pad = (navigator.getGamepads ? [...navigator.getGamepads()] : []).find(p => p && p.connected);
  const fromPad = pad ? targetFromPad(pad) : ZERO;
  const usePad = fromPad.vx || fromPad.vy || fromPad.yaw;
  drive.source = usePad ? `gamepad (${pad.id.slice(0, 30)})` : "keyboard";
  const target = usePad ? fromPad : targetFromKeys(drive.keys);
  if (JSON.stringify(target) !== JSON.stringify(drive.target)) { drive.target = target; post(); }
}
window.addEventListener("keydown", ev => {
  if (ev.target.tagName === "INPUT") return;
  if (ev.key === " ") { drive.braking = true; drive.keys.clear(); ev.preventDefault(); retarget(); post(); return; }
  if (ev.key === "Shift") drive.keys.add("Shift");
  if (KEYS[ev.key]) { drive.keys.add(KEYS[ev.key]); drive.braking = false; ev.preventDefault(); }
  retarget();
  post();
});
window.addEventListener("keyup", ev => {
  if (ev.key === "Shift") drive.keys.delete("Shift");
  if (KEYS[ev.key]) drive.keys.delete(KEYS[ev.key]);
  retarget();
});
window.addEventListener("blur", () => { drive.keys.clear(); retarget(); });  // a key released elsewhere must not stick
setInterval(retarget, 50);  // gamepads are polled, not evented

function show(id, text) { document.getElementById(id).textContent = text; }
sender.onmessage = ev => {
  const m = ev.data;
  if (m.error) { const el = document.getElementById("error"); el.hidden = false; el.textContent = m.error; return; }
  if (m.session) { drive.session = m.session; return; }
  drive.command = m.command;
  drive.rate = m.rate;
  const c = m.command, t = m.target, s = drive.session;
  show("target", `vx ${t.vx.toFixed(2)}  vy ${t.vy.toFixed(2)}  yaw ${t.yaw.toFixed(2)}`);
  show("command", `vx ${c.vx.toFixed(2)}  vy ${c.vy.toFixed(2)}  yaw ${c.yaw.toFixed(2)}`);
  show("rate", `${m.rate} commands/s · ${drive.source}${m.braking ? " · stopping" : ""}`);
  if (s) {
    const r = s.robot;
    show("measured", `vx ${r.vx.toFixed(2)}  vy ${r.vy.toFixed(2)}  yaw ${r.yaw_rate.toFixed(2)} · speed ${r.speed.toFixed(2)} m/s`);
    show("state", `${s.policy.label} · mode ${s.mode_label} · ${s.on_clip ? "clip " + s.clip : "no clip underneath"}` +
                  ` · falls ${s.falls}` + (s.recording ? ` · recording ${s.recording.seconds.toFixed(1)} s` : ""));
  }
};
