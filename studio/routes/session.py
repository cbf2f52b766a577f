"""The live session (pause, speed, stepping, reset onto the clip or standing where the robot is, what a
fall does, its timers, events and metrics) and headless rollouts with their saved evaluations."""

from __future__ import annotations

import json
import time
from typing import Literal

from fastapi import APIRouter, Query
from pydantic import Field

from bfm.interface import INTERFACE
from studio.control import MODE_PATTERNS, VR_TARGETS
from studio.routes.common import READ, WRITE, ClipName, Int, Snapshot, Strict, StudioDep, answers, command
from studio.routes.control import BlendRequest, MaskName, ModeName, Seconds
from studio.session import FALL_ACTIONS

router = APIRouter(tags=["session"], responses=READ)


class ResetRequest(Strict):
    clip: ClipName | None = None
    time: Seconds | None = None


class PauseRequest(Strict):
    paused: bool


class SpeedRequest(Strict):
    speed: float = Field(ge=0.0, le=4.0, description="simulated seconds per second", examples=[1.0])


class FallRequest(Strict):
    on_fall: Literal[FALL_ACTIONS] = Field(description="after a fall: reset onto the clip (with no clip "
                                           "underneath: stand where it is), stand up where it is, or pause")


class StepRequest(Strict):
    steps: Int = Field(1, ge=1, le=500, description="control steps (50 Hz)")


class RolloutRequest(Strict):
    clips: list[ClipName] = Field(min_length=1, max_length=16)
    seconds: float = Field(2.0, gt=0.0, le=20.0)
    mode: ModeName | None = None
    mask: list[MaskName] | None = Field(None, min_length=1, max_length=INTERFACE.num_elements)
    blend: BlendRequest | None = None
    lam: float | None = Field(None, ge=0.0, le=3.0)
    save: bool = Field(False, description="also keep the result as an evaluation table")

    model_config = {"json_schema_extra": {"examples": [{"clips": ["<clip>"], "seconds": 1.0, "mode": "tracking"}]}}


@router.get("/api/health", tags=["studio"], response_model=dict[str, bool])
def health():
    return {"ok": True}


@router.get("/api/info", tags=["studio"])
def info(studio: StudioDep):
    return {"urls": studio.urls, "modes": MODE_PATTERNS, "vr_targets": list(VR_TARGETS)}


@router.get("/api/session", response_model=Snapshot)
def get_session(studio: StudioDep):
    return studio.session.snapshot()


def _reset(studio, req: ResetRequest) -> None:
    if req.clip is not None:
        studio.require_clips([req.clip])
    studio.session.reset(req.clip, req.time)


command(router, "POST", "/api/session/reset", "reset", _reset, ResetRequest, errors=(404,))
command(router, "POST", "/api/session/pause", "pause", lambda st, r: st.session.set_paused(r.paused), PauseRequest)
command(router, "PUT", "/api/session/speed", "speed", lambda st, r: st.session.set_speed(r.speed), SpeedRequest)
command(router, "POST", "/api/session/stand", "stand", lambda st, _: st.session.stand())
command(router, "PUT", "/api/session/on_fall", "on_fall", lambda st, r: st.session.set_on_fall(r.on_fall), FallRequest)


@router.post("/api/session/step", response_model=Snapshot, responses={**WRITE, **answers(409)})
def step(req: StepRequest, studio: StudioDep):
    return studio.session.step(req.steps)


@router.get("/api/session/stats")
def stats(studio: StudioDep):
    return studio.session.stats()


@router.post("/api/session/stats/clear", responses=WRITE)
def clear_stats(studio: StudioDep):
    studio.session.clear_stats()
    return studio.session.stats()


@router.get("/api/session/events", responses=answers(422))
def events(studio: StudioDep, limit: int = Query(50, ge=1, le=200)):
    return studio.session.read(lambda s: list(s.events)[-limit:])


@router.get("/api/session/metrics")
def metrics(studio: StudioDep):
    return studio.session.read(lambda s: list(s.metrics))


@router.post("/api/rollouts", tags=["rollouts"], responses={**WRITE, **answers(404)})
def rollouts(req: RolloutRequest, studio: StudioDep):
    studio.require_clips(req.clips)
    result = studio.session.rollout(req.clips, req.seconds, req.mode, req.mask,
                                    req.blend.model_dump(exclude_none=True) if req.blend else None, req.lam)
    if req.save:
        folder = studio.eval_dirs[0]
        folder.mkdir(parents=True, exist_ok=True)
        name = f"rollout-{time.strftime('%Y%m%d-%H%M%S')}-{int(time.time() * 1000) % 1000:03d}.json"
        table = {"title": f"{result['policy']}, mode {result['mode']}, {req.seconds:g} s", "created": time.time(),
                 **result}
        (folder / name).write_text(json.dumps(table, indent=1))
        result["saved"] = name
    return result


@router.get("/api/evaluations", tags=["rollouts"])
def evaluations(studio: StudioDep):
    tables = []
    for folder in studio.eval_dirs:
        for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
            try:
                tables.append({"name": path.name, "folder": str(folder), "modified": path.stat().st_mtime,
                               "content": json.loads(path.read_text())})
            except (OSError, ValueError):
                continue
    tables.sort(key=lambda t: t["modified"], reverse=True)
    return tables[:20]
