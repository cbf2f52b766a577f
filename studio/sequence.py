"""Sequences: behaviours composed over time.

A sequence is a list of segments, each a control mode with its goal source (a clip from a time, a velocity
command, VR targets placed relative to where the robot's head and hands are when the segment starts, or
a composition of two modes with α), a λ, a duration and a blend-in time. Over the blend-in, z moves from
what the previous segment's controls give to what this one's give, by linear interpolation of the two
latents (a latent model only; a tracker switches at once). The session plays a sequence tick by tick
(``SequenceRun``), from a standing start by default.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from studio.control import MODES, VR_TARGETS, Controls

MAX_SEGMENTS = 64
MAX_TOTAL_S = 600.0


@dataclasses.dataclass(frozen=True)
class Segment:
    mode: str = "tracking"  # a mode preset (studio.control.MODES)
    seconds: float = 2.0
    blend_in: float = 0.5  # seconds of latent interpolation from the previous segment
    clip: str | None = None  # the reference clip, from clip_time (None: the one playing)
    clip_time: float = 0.0
    velocity: tuple[float, float, float] | None = None  # vx, vy, yaw rate: turns the command on
    vr: dict[str, tuple[float, float, float]] | None = None  # target offsets (heading frame) from the robot
    compose: tuple[str, str, float] | None = None  # mode A, mode B, α
    lam: float = 0.0

    def check(self, clips: list[str]) -> None:
        for mode in (self.mode, *(self.compose[:2] if self.compose else ())):
            if mode not in MODES:
                raise ValueError(f"unknown mode '{mode}'; modes are {sorted(MODES)}")
        if self.clip is not None and self.clip not in clips:
            raise KeyError(f"unknown clip '{self.clip}'")
        unknown = set(self.vr or ()) - set(VR_TARGETS)
        if unknown:
            raise ValueError(f"unknown VR targets {sorted(unknown)}; targets are {list(VR_TARGETS)}")

    def controls(self, base: Controls, on_robot: np.ndarray, heading: np.ndarray) -> Controls:
        """The controls this segment asks for, from ``base`` (what the session had); ``on_robot`` are the
        VR targets at the robot's head and hands now, ``heading`` its heading rotation (3 x 3)."""
        c = base.copy()
        c.mask = MODES[self.mode].copy()
        c.velocity_enabled = self.velocity is not None
        c.velocity = np.array(self.velocity if self.velocity is not None else (0.0, 0.0, 0.0), dtype=float)
        c.vr_enabled = self.vr is not None
        if self.vr is not None:
            c.vr_targets = np.array(on_robot, dtype=float)
            for name, offset in self.vr.items():
                c.vr_targets[VR_TARGETS.index(name)] += heading @ np.asarray(offset, dtype=float)
        c.blend_enabled = self.compose is not None
        if self.compose is not None:
            c.blend_a, c.blend_b, c.alpha = self.compose[0], self.compose[1], float(self.compose[2])
        c.lam = float(self.lam)
        return c


def check_sequence(segments: list[Segment], clips: list[str]) -> None:
    if not 1 <= len(segments) <= MAX_SEGMENTS:
        raise ValueError(f"a sequence has 1 to {MAX_SEGMENTS} segments")
    if sum(s.seconds for s in segments) > MAX_TOTAL_S:
        raise ValueError(f"a sequence lasts at most {MAX_TOTAL_S:g} s")
    for segment in segments:
        segment.check(clips)


@dataclasses.dataclass
class SequenceRun:
    """Where a playing sequence is: the segment, the seconds into it, the controls it blends from."""

    segments: list[Segment]
    index: int = -1  # -1: not started; the first tick starts segment 0
    elapsed: float = 0.0
    previous: Controls | None = None

    def due(self, dt: float) -> bool:
        """Advance the clock by a tick; True when the next segment starts now."""
        if self.index < 0:
            return True
        self.elapsed += dt
        return self.elapsed >= self.segments[self.index].seconds - 1e-9

    @property
    def finished(self) -> bool:
        return self.index >= len(self.segments)

    def weight(self) -> float:
        """How far the blend-in has come: 0 on the previous segment's latent, 1 on this one's."""
        blend = self.segments[self.index].blend_in
        return 1.0 if blend <= 0.0 or self.previous is None else min(1.0, self.elapsed / blend)

    def state(self) -> dict:
        return {"segment": self.index, "elapsed": round(self.elapsed, 3), "of": len(self.segments)}
