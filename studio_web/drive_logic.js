// The drive page's arithmetic, shared by the page, its sending worker and the tests (node): what is
// pressed becomes a target command, and the command sent eases towards it.
const SEND_HZ = 25;
const GAITS = {walk: {vx: 0.5, vy: 0.3, yaw: 0.8}, fast: {vx: 1.2, vy: 0.5, yaw: 1.2}};
const ACCEL = {vx: 1.0, vy: 1.0, yaw: 2.0};  // per second: 0 to a walk in half a second
const BRAKE = 2.5;  // Space: ramps down this many times faster, still without a jump
const DEADZONE = 0.15;
const ZERO = {vx: 0, vy: 0, yaw: 0};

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

if (typeof module !== "undefined") module.exports = {SEND_HZ, GAITS, ACCEL, BRAKE, ZERO, targetFromKeys, targetFromPad, ramp};
