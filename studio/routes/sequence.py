"""The session's sequence: segments of behaviour over time (``studio.sequence``). PUT one as JSON, GET it
back to save it, play it from a standing start, stop it."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter
from pydantic import Field

from studio.routes.common import READ, WRITE, Answer, ClipName, Strict, StudioDep, answers, command
from studio.routes.control import ModeName, Seconds
from studio.sequence import MAX_SEGMENTS, Segment

router = APIRouter(tags=["sequence"], responses=READ)
Offset = Annotated[list[Annotated[float, Field(ge=-2.0, le=2.0)]], Field(min_length=3, max_length=3,
                                                                          description="metres, heading frame")]


class VrOffsets(Strict):
    head: Offset | None = None
    left_hand: Offset | None = None
    right_hand: Offset | None = None


class Composition(Strict):
    mode_a: ModeName
    mode_b: ModeName
    alpha: float = Field(ge=0.0, le=1.0)


class Velocity(Strict):
    vx: float = Field(0.0, ge=-3.0, le=3.0)
    vy: float = Field(0.0, ge=-2.0, le=2.0)
    yaw_rate: float = Field(0.0, ge=-3.0, le=3.0)


class SegmentModel(Strict):
    mode: ModeName
    seconds: float = Field(gt=0.0, le=120.0)
    blend_in: float = Field(0.5, ge=0.0, le=5.0, description="seconds of latent interpolation from the last segment")
    clip: ClipName | None = None
    clip_time: Seconds = 0.0
    velocity: Velocity | None = None
    vr: VrOffsets | None = Field(None, description="targets offset from the robot's head and hands ({}: on them)")
    compose: Composition | None = None
    lam: float = Field(0.0, ge=0.0, le=3.0)

    def segment(self) -> Segment:
        v, c = self.velocity, self.compose
        return Segment(self.mode, self.seconds, self.blend_in, self.clip, self.clip_time,
                       None if v is None else (v.vx, v.vy, v.yaw_rate),
                       None if self.vr is None else {k: tuple(o) for k, o in self.vr.model_dump().items() if o},
                       None if c is None else (c.mode_a, c.mode_b, c.alpha), self.lam)


class SequenceRequest(Strict):
    segments: list[SegmentModel] = Field(min_length=1, max_length=MAX_SEGMENTS)

    model_config = {"json_schema_extra": {"examples": [{"segments": [
        {"mode": "locomotion", "seconds": 2.0, "velocity": {"vx": 0.0}},
        {"mode": "locomotion", "seconds": 4.0, "velocity": {"vx": 0.5}},
        {"mode": "locomotion", "seconds": 3.0, "velocity": {"yaw_rate": 0.8}},
        {"mode": "vr", "seconds": 3.0, "vr": {"right_hand": [0.1, 0.0, 0.5]}}]}]}}


class PlayRequest(Strict):
    standing: bool = Field(True, description="start from the standing pose where the robot is")


class SequenceState(Answer):
    segments: list[dict]
    playing: dict | None = Field(description="segment (index), elapsed (s) and of (segments), or null")


def _segment_json(segment: Segment) -> dict:
    out = {"mode": segment.mode, "seconds": segment.seconds, "blend_in": segment.blend_in, "lam": segment.lam}
    if segment.clip is not None:
        out.update(clip=segment.clip, clip_time=segment.clip_time)
    if segment.velocity is not None:
        out["velocity"] = dict(zip(("vx", "vy", "yaw_rate"), segment.velocity, strict=True))
    if segment.vr is not None:
        out["vr"] = {k: list(v) for k, v in segment.vr.items()}
    if segment.compose is not None:
        out["compose"] = dict(zip(("mode_a", "mode_b", "alpha"), segment.compose, strict=True))
    return out


def _state(studio) -> dict:
    return studio.session.read(lambda s: {
        "segments": [_segment_json(g) for g in s.sequence],
        "playing": None if s.sequence_run is None else s.sequence_run.state()})


@router.get("/api/sequence", response_model=SequenceState)
def sequence(studio: StudioDep):
    """The sequence as JSON that PUT takes back (save it; load it again later)."""
    return _state(studio)


@router.put("/api/sequence", response_model=SequenceState, responses={**WRITE, **answers(404, 409)})
def set_sequence(req: SequenceRequest, studio: StudioDep):
    studio.require_clips([g.clip for g in req.segments if g.clip])
    studio.session.set_sequence([g.segment() for g in req.segments])
    return _state(studio)


command(router, "POST", "/api/sequence/play", "play_sequence",
        lambda st, r: st.session.play_sequence(r.standing), PlayRequest, errors=(409,))
command(router, "POST", "/api/sequence/stop", "stop_sequence", lambda st, _: st.session.stop_sequence())
