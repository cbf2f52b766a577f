// The drive page's sender, in a worker of its own: its clock is not the page's, so a 3D view rendering
// in software beside it (which starves the page's own timers) cannot slow the commands below SEND_HZ.
// The page posts {on, target, braking} when they change; this ramps, sends one request at a time and
// posts back {command, session, rate}.
importScripts("drive_logic.js");

const state = {on: false, target: ZERO, braking: false, command: ZERO, sent: [], inFlight: false};
const round = v => Math.round(v * 1000) / 1000;

self.onmessage = ev => {
  Object.assign(state, ev.data);
  if (ev.data.on === false || ev.data.reset) state.command = ZERO;
};

async function send() {
  state.inFlight = true;
  const c = state.command;
  try {
    const response = await fetch("/api/goals/velocity", {
      method: "PUT", headers: {"content-type": "application/json"}, credentials: "same-origin",
      body: JSON.stringify({enabled: true, vx: round(c.vx), vy: round(c.vy), yaw_rate: round(c.yaw)})});
    const body = await response.json();
    if (!response.ok) throw new Error(JSON.stringify(body.detail));
    state.sent.push(Date.now());
    self.postMessage({session: body});
  } catch (e) {
    self.postMessage({error: e.message});
  } finally {
    state.inFlight = false;
  }
}

let last = Date.now();
setInterval(() => {
  const now = Date.now();
  const dt = Math.min(0.2, (now - last) / 1000);
  last = now;
  state.sent = state.sent.filter(t => now - t < 1000);
  if (!state.on) return;
  const target = state.braking ? ZERO : state.target;
  state.command = ramp(state.command, target, dt, state.braking);
  if (!state.inFlight) send();  // never pile requests up behind a slow answer
  self.postMessage({command: state.command, target, rate: state.sent.length, braking: state.braking});
}, 1000 / SEND_HZ);
