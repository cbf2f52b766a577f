"""The studio's one domain state: the simulated G1, the model driving it and everything a person steers.

The viser view and the REST API both call these methods and read ``snapshot()``; neither keeps state of
its own. A lock serialises commands and ticks, so a change made between two ticks is used by the next one
(``latency`` records that). The simulation never takes the process down: a fall, an unstable or
non-finite state, or a model that raises resets the robot onto the clip and is reported as an event;
after a fall the ``on_fall`` setting chooses between the clip, standing up where the robot is, or pausing.

Modes whose goals all come from live commands (VR, locomotion) run with no clip underneath: the reference
clock stands still, so a clip's end never resets the robot, and a reset leaves it where it is.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from pathlib import Path

import numpy as np
import torch

from bfm.foundation.modes import mode_mask
from bfm.interface import INTERFACE, MaskError
from bfm.motion.clip import ClipError
from bfm.motion.library import MotionLibrary, split_paths
from bfm.robot import G1
from bfm.sim.env import EnvConfig, TrackingEnv
from bfm.sim.randomization import RandomizationConfig
from studio import control
from studio.control import MODES, VR_TARGETS, Controls
from studio.control_loop import ControlLoop, LoopTimers
from studio.policy import NO_CHECKPOINT, NONE, CheckpointError, LoadedPolicy, load_policy, remember
from studio.recording import Recorder, SessionRecording
from studio.sequence import Segment, SequenceRun
from studio.sequence_playback import VR_BODIES, SequencePlayback
from studio.session_errors import ConflictError, SessionError

# After a fall: back onto the clip (in a mode with no clip: standing where the robot is), standing up
# where it is, or pausing with the robot where it lies.
FALL_ACTIONS = ("clip", "stand", "pause")


@dataclasses.dataclass(frozen=True)
class SessionConfig:
    clips: tuple[str, ...] | None = None  # None: every fetched clip
    clip: str | None = None  # the clip to start on (default: the first)
    upload_dir: Path | None = None  # uploaded clips join the library
    state_dir: Path | None = None  # where the last loaded checkpoint is remembered (None: nowhere)
    on_fall: str = "clip"  # after a fall: one of FALL_ACTIONS
    rate_hz: float = 50.0
    loop_clip: bool = True
    history_s: float = 10.0  # live metrics kept for the plot
    realtime: bool = True  # try real-time scheduling for the control loop thread


def _env_config() -> EnvConfig:
    # One world, no randomisation, no episode limit: the studio decides about falls and clip ends itself.
    return EnvConfig(num_envs=1, randomization=RandomizationConfig(enabled=False), nthread=1,
                     max_episode_s=1.0e9)


def load_library(clips: tuple[str, ...] | None, upload_dir: Path | None = None) -> MotionLibrary:
    """The fetched clips (all, or those named), then every uploaded clip."""
    paths = split_paths("all")
    if clips is not None:
        by_name = {p.stem: p for p in paths}
        missing = [c for c in clips if c not in by_name]
        if missing:
            raise SessionError(f"unknown clips {missing}; fetched clips: {sorted(by_name)}")
        paths = [by_name[c] for c in clips]
    if upload_dir is not None and upload_dir.is_dir():
        paths += sorted(upload_dir.glob("[!.]*.npz"))
    return MotionLibrary.from_files(paths)


class Session(SequencePlayback, SessionRecording):
    """The coordinator: the sim, the model, the controls and the clip; the commands that change them, the
    tick that acts on them, and what the adapters read. Sequence playback (``studio.sequence_playback``)
    and recording (``studio.recording``) are its parts in their own modules; the loop thread and its
    timers are ``studio.control_loop``'s."""

    def __init__(self, config: SessionConfig = SessionConfig(), library: MotionLibrary | None = None):
        self.config = config
        self.library = library if library is not None else load_library(config.clips, config.upload_dir)
        upload_dir = config.upload_dir
        self.uploaded = {n for n in self.library.names if upload_dir and (upload_dir / f"{n}.npz").is_file()}
        self.env = TrackingEnv(_env_config(), self.library)
        self.stand_height = control.standing_height(self.env.backend.model)
        if config.on_fall not in FALL_ACTIONS:
            raise SessionError(f"on_fall must be one of {FALL_ACTIONS}")
        self.on_fall = config.on_fall
        self.dt = self.env.dt
        self.lock = threading.RLock()
        self.controls = Controls()
        self.policy: LoadedPolicy = NONE
        self.paused = False
        self.speed = 1.0
        self.clip_id = self.library.clip_index(config.clip) if config.clip else 0
        self.ticks = 0
        self.events: collections.deque = collections.deque(maxlen=200)
        self.metrics: collections.deque = collections.deque(maxlen=int(config.history_s * config.rate_hz))
        self.timers = LoopTimers()
        self.loop = ControlLoop(self.tick, config.rate_hz, config.realtime, self.timers)
        self.falls = 0
        self.version = 0
        self.z: np.ndarray | None = None
        self.last_goal = torch.zeros(INTERFACE.goal_dim)
        self.ref_qpos = np.zeros(7 + G1.num_joints)
        self.recorder: Recorder | None = None
        self.sequence: list[Segment] = []
        self.sequence_run: SequenceRun | None = None
        self._reset_on_clip(0.0, "start", f"started on clip '{self.clip_name}'")
        self.snap_vr()

    # --- small helpers ----------------------------------------------------------------------------
    @property
    def clip_name(self) -> str:
        return self.library.names[self.clip_id]

    @property
    def time(self) -> float:
        return float(self.env.times[0])

    def _event(self, kind: str, message: str) -> None:
        self.events.append({"tick": self.ticks, "time": time.time(), "sim_time": round(self.time, 3),
                            "kind": kind, "message": message})

    def _changed(self) -> None:
        self.version += 1
        self.timers.changed(self.version, self.ticks)

    @property
    def on_clip(self) -> bool:
        """Whether a clip plays underneath: a tracker always tracks one; a latent model (or none) only
        while some goal element in use comes from the reference."""
        tracker = self.policy.kind != "none" and not self.policy.is_latent
        return tracker or control.uses_clip(self.controls)

    def _reset_on_clip(self, t: float, kind: str, message: str) -> None:
        t = float(np.clip(t, 0.0, float(self.library.duration[self.clip_id])))
        before = self.env.backend.qpos[0, :7].copy()
        self.env.reset_to(torch.tensor([0]), torch.tensor([self.clip_id]), torch.tensor([t]))
        ref = self.env.reference()
        self.ref_qpos = torch.cat((ref.root_pos[0], ref.root_quat[0], ref.joint_pos[0])).numpy()
        self._moved(before, kind, message)

    def _stand(self, kind: str, message: str) -> None:
        """The standing pose at the robot's place and heading, at rest (the clip's clock is not moved)."""
        before = self.env.backend.qpos[0, :7].copy()
        root = before if np.all(np.isfinite(before)) else self.ref_qpos[:7]
        qpos = control.standing_qpos(root, self.stand_height)
        self.env.place(torch.tensor([0]), qpos[None], np.zeros((1, self.env.backend.model.nv)))
        self._moved(before, kind, message)

    def _moved(self, before: np.ndarray, kind: str, message: str) -> None:
        """After the robot was put somewhere else: VR targets go with it, and the change is an event."""
        after = self.env.backend.qpos[0, :7]
        if np.all(np.isfinite(before)):
            self.controls.vr_targets = control.carry_vr_targets(self.controls.vr_targets, before, after)
        self._event(kind, message)

    # --- commands: the only way state changes -----------------------------------------------------
    def set_mode(self, mode: str) -> None:
        with self.lock:
            mask = mode_mask(mode)
            self.controls.mask = mask
            self.controls.vr_enabled = mode == "vr"
            self.controls.velocity_enabled = mode == "locomotion"
            if mode == "vr":
                self.snap_vr()
            self._changed()

    def set_mask(self, mask) -> None:
        """A whole mask: element names (list of str) or one bit per element."""
        with self.lock:
            if len(mask) and all(isinstance(m, str) for m in mask):
                bits = INTERFACE.select(list(mask))
            else:
                bits = INTERFACE.check_mask(np.asarray(mask)).numpy()
                if bits.ndim != 1:
                    raise MaskError("the session takes one mask, not a batch")
            self.controls.mask = bits.astype(bool)
            self._changed()

    def set_mask_bits(self, changes: dict[str, bool]) -> None:
        """Turn named elements or groups on or off, leaving the rest as they are."""
        with self.lock:
            mask = self.controls.mask.copy()
            for pattern, on in changes.items():
                mask[INTERFACE.select([pattern])] = bool(on)
            self.controls.mask = mask
            self._changed()

    def set_vr(self, enabled: bool | None = None, targets: dict[str, list[float]] | None = None) -> None:
        with self.lock:
            new = self.controls.vr_targets.copy()
            for name, pos in (targets or {}).items():
                if name not in VR_TARGETS:
                    raise SessionError(f"unknown VR target '{name}'; targets are {list(VR_TARGETS)}")
                new[VR_TARGETS.index(name)] = pos
            if not np.all(np.isfinite(new)):
                raise SessionError("VR targets must be finite")
            self.controls.vr_targets = new
            if enabled is not None:
                self.controls.vr_enabled = bool(enabled)
            self._changed()

    def snap_vr(self) -> None:
        """VR targets onto the robot's current head and hands."""
        with self.lock:
            robot = self.env.robot
            self.controls.vr_targets = control.vr_targets_on_robot(robot.body_pos[0, VR_BODIES].double().numpy(),
                                                                   robot.root_quat[0].double().numpy())
            self._changed()

    def set_velocity(self, enabled: bool | None = None, vx: float | None = None, vy: float | None = None,
                     yaw_rate: float | None = None) -> None:
        with self.lock:
            vel = self.controls.velocity.copy()
            for k, v in enumerate((vx, vy, yaw_rate)):
                if v is not None:
                    vel[k] = v
            self.controls.velocity = vel
            if enabled is not None:
                self.controls.velocity_enabled = bool(enabled)
            self._changed()

    def set_blend(self, enabled: bool | None = None, mode_a: str | None = None, mode_b: str | None = None,
                  alpha: float | None = None) -> None:
        with self.lock:
            for m in (mode_a, mode_b):
                if m is not None and m not in MODES:
                    raise SessionError(f"unknown mode '{m}'; modes are {sorted(MODES)}")
            c = self.controls
            c.blend_enabled = c.blend_enabled if enabled is None else bool(enabled)
            c.blend_a = mode_a or c.blend_a
            c.blend_b = mode_b or c.blend_b
            c.alpha = c.alpha if alpha is None else float(alpha)
            self._changed()

    def set_lambda(self, lam: float) -> None:
        with self.lock:
            self.controls.lam = float(lam)
            self._changed()

    def set_clip(self, clip: str, t: float = 0.0) -> None:
        with self.lock:
            if clip not in self.library.names:
                raise SessionError(f"unknown clip '{clip}'; clips are {self.library.names}")
            self.clip_id = self.library.clip_index(clip)
            self._reset_on_clip(t, "clip", f"switched to clip '{clip}' at {t:.2f} s")
            self._changed()

    def seek(self, t: float) -> None:
        with self.lock:
            self._reset_on_clip(t, "seek", f"moved to {t:.2f} s of '{self.clip_name}'")
            self._changed()

    def reset(self, clip: str | None = None, t: float | None = None) -> None:
        with self.lock:
            if clip is not None:
                self.set_clip(clip, t or 0.0)
            else:
                self._reset_on_clip(self.time if t is None else t, "reset", "reset onto the clip")

    def stand(self) -> None:
        """A standing pose where the robot is now, facing where it faces."""
        with self.lock:
            self._stand("stand", "standing where the robot was")
            self._changed()

    def set_on_fall(self, action: str) -> None:
        with self.lock:
            if action not in FALL_ACTIONS:
                raise SessionError(f"on_fall must be one of {FALL_ACTIONS}")
            self.on_fall = action
            self._changed()

    def set_paused(self, paused: bool) -> None:
        with self.lock:
            self.paused = bool(paused)

    def set_speed(self, speed: float) -> None:
        with self.lock:
            self.speed = float(speed)

    def step(self, steps: int) -> dict:
        """Headless stepping of the live session (only while paused, so the loop does not race it)."""
        with self.lock:
            if not self.paused:
                raise ConflictError("pause the session before stepping it by hand")
            for _ in range(steps):
                self._tick()
            return self.snapshot()

    def load_checkpoint(self, kind: str, path: str) -> LoadedPolicy:
        loaded = load_policy(kind, path)  # slow part outside the lock; raises CheckpointError
        with self.lock:
            self.policy = loaded
            self._event("checkpoint", f"loaded {loaded.label}")
            self._changed()
        self._remember(loaded)
        return loaded

    def perform(self, clip: str, kind: str, path: str) -> LoadedPolicy:
        """Play ``clip`` from its start with a model that learned it (a residual policy): the model is
        loaded, a playing sequence stops, the robot is put on the clip's first frame and the loop runs."""
        loaded = load_policy(kind, path)  # slow part outside the lock; raises CheckpointError
        with self.lock:
            if clip not in self.library.names:
                raise SessionError(f"unknown clip '{clip}'; clips are {self.library.names}")
            self.policy = loaded
            self.sequence_run = None
            self.clip_id = self.library.clip_index(clip)
            self._reset_on_clip(0.0, "checkpoint", f"performing '{clip}' with {loaded.label}")
            self.paused = False
            self._changed()
        self._remember(loaded)
        return loaded

    def _remember(self, loaded: LoadedPolicy) -> None:
        if self.config.state_dir is not None:
            try:
                remember(self.config.state_dir, loaded)
            except OSError as exc:  # a read-only state folder costs the memory, not the model
                self._event("checkpoint", f"could not remember the model: {exc}")

    def unload_checkpoint(self) -> None:
        with self.lock:
            self.policy = NONE
            self.z = None
            self._event("checkpoint", NO_CHECKPOINT)
            self._changed()

    def add_clip(self, clip, frames: dict | None = None) -> str:
        """Add a validated clip to the library (the env keeps its state). Only the new clip's kinematics
        are computed (or ``frames``, computed elsewhere: ``reference_frames``), outside the lock."""
        with self.lock:
            if clip.name in self.library.names:
                raise ConflictError(f"a clip named '{clip.name}' is already in the library")
            library = self.library
        grown = library.appended(clip, frames)  # copies the tables: outside the lock, torch drops the GIL
        with self.lock:
            if self.library is not library:
                raise ConflictError("the library changed meanwhile; upload again")
            self.library = grown
            self.env.set_library(grown)
            self.uploaded.add(clip.name)
            self._event("clip", f"added clip '{clip.name}'")
            self._changed()
        return clip.name

    def remove_clip(self, name: str) -> None:
        """Drop an uploaded clip from the library; the session moves to the first clip if it played it."""
        with self.lock:
            if name not in self.library.names:
                raise SessionError(f"unknown clip '{name}'")
            if name not in self.uploaded:
                raise ConflictError(f"'{name}' is a fetched clip: only uploaded clips can be deleted")
            library = self.library
        smaller = library.without(name)
        with self.lock:
            if self.library is not library:
                raise ConflictError("the library changed meanwhile; try again")
            playing = self.clip_name
            self.library = smaller
            self.uploaded.discard(name)
            if playing == name:
                self.clip_id = 0
                self.env.set_library(smaller, torch.zeros(1, dtype=torch.long))
                self._reset_on_clip(0.0, "clip", f"deleted clip '{name}'; switched to '{self.clip_name}'")
            else:
                self.clip_id = smaller.clip_index(playing)
                self.env.set_library(smaller, torch.tensor([self.clip_id]))
                self._event("clip", f"deleted clip '{name}'")
            self._changed()

    def rollout(self, clips: list[str], seconds: float, mode: str | None = None, mask=None,
                blend: dict | None = None, lam: float | None = None) -> dict:
        """Headless rollouts of the loaded model on clips, under the session's controls or the given ones;
        the live session is not touched."""
        with self.lock:
            unknown = [c for c in clips if c not in self.library.names]
            if unknown:
                raise SessionError(f"unknown clips {unknown}; clips are {self.library.names}")
            library, policy, controls = self.library, self.policy, self.controls.copy()
        if mode is not None:
            controls.mask = mode_mask(mode)
        if mask is not None:
            controls.mask = INTERFACE.select(list(mask))
        if blend is not None:
            for m in (blend.get("mode_a"), blend.get("mode_b")):
                if m is not None and m not in MODES:
                    raise SessionError(f"unknown mode '{m}'; modes are {sorted(MODES)}")
            controls.blend_enabled = blend.get("enabled", True)
            controls.blend_a = blend.get("mode_a") or controls.blend_a
            controls.blend_b = blend.get("mode_b") or controls.blend_b
            controls.alpha = blend.get("alpha", controls.alpha)
        if lam is not None:
            controls.lam = lam
        rows = control.rollout(library, policy, controls, [library.clip_index(c) for c in clips], seconds)
        return {"policy": policy.label, "mode": controls.mode, "mask": INTERFACE.names_of(controls.mask),
                "blend": controls.blend_enabled and policy.is_latent,
                "lambda": controls.lam if policy.is_latent else 0.0,
                "seconds": seconds, "clips": rows,
                "note": "" if policy.is_latent else "masks, blend and λ do not reach a tracker or no model: "
                                                     "these rows are tracking of the reference"}

    # --- the loop ---------------------------------------------------------------------------------
    def tick(self) -> None:
        with self.lock:
            if not self.paused:
                self._tick()

    def _tick(self) -> None:
        start, cpu_start = time.perf_counter(), time.thread_time()
        env, version = self.env, self.version
        try:
            previous = self._advance_sequence() if self.sequence_run is not None else None
            decision = control.decide(env, self.policy, self.controls, previous=previous)
            applied = time.perf_counter()
            result = env.step_targets(decision.targets, auto_reset=False, with_reward=False)
        except Exception as exc:  # a model or the physics failing must not stop the loop
            self.ticks += 1
            self._reset_on_clip(self.time, "error", f"{type(exc).__name__}: {exc}; reset onto the clip")
            return
        self.ticks += 1
        self.timers.applied(version, applied, self.ticks)
        on_clip = self.on_clip
        if not on_clip:
            env.advance_time(-self.dt)  # no clip underneath: its clock stands still
        elif self.speed != 1.0:
            env.advance_time((self.speed - 1.0) * self.dt)
        self.z = None if decision.z is None else decision.z[0].numpy().copy()
        self.last_goal = decision.goal[0]
        if self.recorder is not None:
            self._record()
        ref = result.ref
        self.ref_qpos = torch.cat((ref.root_pos[0], ref.root_quat[0], ref.joint_pos[0])).numpy()
        if bool(result.unstable[0]):
            self._reset_on_clip(self.time, "unstable", "the physics became unstable; reset onto the clip")
        elif bool(control.fallen(env)[0]):
            self.falls += 1
            self._after_fall(on_clip)
        elif on_clip and self.time >= float(self.library.duration[self.clip_id]) - 1e-6:
            if self.config.loop_clip:
                self._reset_on_clip(0.0, "clip_end", f"'{self.clip_name}' ended; restarted it")
            else:
                self.paused = True
                self._event("clip_end", f"'{self.clip_name}' ended; paused")
        else:
            metrics = control.live_metrics(env, result, decision.goal, self.controls, on_clip)
            self.metrics.append({"t": round(self.time, 3), "session_t": round(self.ticks * self.dt, 3), **metrics})
        self.timers.ticked(start, cpu_start)

    def _after_fall(self, on_clip: bool) -> None:
        fell = f"the robot fell ({self.falls} so far)"
        if self.on_fall == "pause":
            self.paused = True
            self._event("fall", f"{fell}; paused where it lies (reset or stand to go on)")
        elif self.on_fall == "clip" and on_clip:
            self._reset_on_clip(self.time, "fall", f"{fell}; reset onto the clip")
        else:
            self._stand("fall", f"{fell}; standing up where it was")

    def start(self) -> None:
        if not self.loop.running:
            self.timers.forget_changes()  # changes made before the loop runs have no "next tick" to measure
            self.loop.start()

    def stop(self) -> None:
        self.loop.stop()

    @property
    def scheduling(self) -> str:
        return self.loop.scheduling

    # --- reading ----------------------------------------------------------------------------------
    def read(self, fn):
        """``fn(session)`` under the lock: the one way an adapter reads several fields consistently."""
        with self.lock:
            return fn(self)

    def render_state(self) -> dict:
        """What the 3D view draws: robot and reference qpos, VR targets."""
        with self.lock:
            return {"robot_qpos": self.env.backend.qpos[0].copy(), "ref_qpos": self.ref_qpos.copy(),
                    "vr_targets": self.controls.vr_targets.copy(), "ticks": self.ticks, "on_clip": self.on_clip}

    def snapshot(self) -> dict:
        with self.lock:
            c, p = self.controls, self.policy
            latent_note = "" if p.is_latent else "blend and λ take effect once a BFM is loaded"
            return {
                "paused": self.paused, "speed": self.speed, "ticks": self.ticks, "version": self.version,
                "clip": self.clip_name, "time": round(self.time, 4),
                "duration": float(self.library.duration[self.clip_id]),
                "policy": {"kind": p.kind, "path": p.path, "label": p.label, "latent": p.is_latent,
                           "clips": list(p.clips)},
                "notice": NO_CHECKPOINT if p.kind == "none" else "",
                "mode": c.mode, "mode_label": control.mode_label(c), "mask": INTERFACE.names_of(c.mask),
                "on_clip": self.on_clip, "on_fall": self.on_fall,
                "vr": {"enabled": c.vr_enabled,
                       "targets": {n: c.vr_targets[k].round(4).tolist() for k, n in enumerate(VR_TARGETS)}},
                "velocity": {"enabled": c.velocity_enabled, "vx": float(c.velocity[0]),
                             "vy": float(c.velocity[1]), "yaw_rate": float(c.velocity[2])},
                "blend": {"enabled": c.blend_enabled, "mode_a": c.blend_a, "mode_b": c.blend_b, "alpha": c.alpha,
                          "effective": p.is_latent},
                "lambda": {"value": c.lam, "effective": p.is_latent},
                "latent_note": latent_note,
                "latent": None if self.z is None else self.z.round(5).tolist(),
                "metrics": self.metrics[-1] if self.metrics else {},
                "last_event": self.events[-1] if self.events else None,
                "falls": self.falls,
                "robot": self._robot_motion(),
                "sequence": {"segments": len(self.sequence),
                             "playing": None if self.sequence_run is None else self.sequence_run.state()},
                "recording": None if self.recorder is None else {
                    "frames": self.recorder.frames, "seconds": round(self.recorder.frames * self.dt, 2),
                    "full": self.recorder.full},
            }

    def _robot_motion(self) -> dict:
        """The robot's measured planar velocity in its heading frame (x forward, y left) and yaw rate."""
        robot = self.env.robot
        w, x, y, z = (float(v) for v in robot.root_quat[0])
        yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        vx_w, vy_w = float(robot.root_lin_vel[0, 0]), float(robot.root_lin_vel[0, 1])
        vx, vy = np.cos(yaw) * vx_w + np.sin(yaw) * vy_w, -np.sin(yaw) * vx_w + np.cos(yaw) * vy_w
        yaw_rate = float(robot.root_ang_vel[0, 2])
        return {"vx": round(float(vx), 4), "vy": round(float(vy), 4), "yaw_rate": round(yaw_rate, 4),
                "speed": round(float(np.hypot(vx, vy)), 4)}

    def stats(self) -> dict:
        with self.lock:
            timers = self.timers.summary()
        return {"ticks": self.ticks, "overruns": timers.pop("overruns"), "rate_hz": self.config.rate_hz,
                "scheduling": self.scheduling, **timers}

    def clear_stats(self) -> None:
        with self.lock:
            self.timers.clear()


__all__ = ["Session", "SessionConfig", "SessionError", "ConflictError", "CheckpointError", "ClipError"]
