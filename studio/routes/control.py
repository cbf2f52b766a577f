"""Control and goals: the mode and its mask, the clip and time the goal comes from, VR targets, the
velocity command, blend and λ. Each answers with the session's snapshot."""

from __future__ import annotations

import itertools
from typing import Annotated, Literal

from annotated_types import Interval
from fastapi import APIRouter
from pydantic import BeforeValidator, Field
from pydantic import Strict as StrictType

from bfm.interface import INTERFACE
from studio.control import MODES, VR_TARGETS
from studio.job_kinds import integral
from studio.routes.common import READ, ClipName, Strict, command

router = APIRouter(tags=["control"], responses=READ)
ModeName = Literal[tuple(MODES)]  # type: ignore[valid-type]
MAX_TIME_S = 3600.0


def _mask_names() -> tuple[str, ...]:
    """Every name a mask accepts: elements, their groups (``root``, ``root.lin_vel``) and axis sets
    (``root.lin_vel.xy``)."""
    names = set(INTERFACE.element_names)
    for name in INTERFACE.element_names:
        parts = name.split(".")
        names.update(".".join(parts[:k]) for k in range(1, len(parts)))
    heads = {n.rpartition(".")[0] for n in INTERFACE.element_names if n.rpartition(".")[2] in ("x", "y", "z")}
    for head in heads:
        for k in (2, 3):
            for axes in itertools.combinations("xyz", k):
                if all(f"{head}.{a}" in INTERFACE.element_names for a in axes):
                    names.add(f"{head}.{''.join(axes)}")
    return tuple(sorted(names))


MaskName = Literal[_mask_names()]  # type: ignore[valid-type]
Seconds = Annotated[float, Field(ge=0.0, le=MAX_TIME_S, description="seconds into the clip (clamped to its end)")]
Horizontal = Annotated[float, StrictType(), Interval(ge=-100.0, le=100.0)]
Height = Annotated[float, StrictType(), Interval(ge=-0.5, le=3.0)]
# A world position (m): within 100 m horizontally, between -0.5 and 3 m high.
Target = Annotated[tuple[Horizontal, Horizontal, Height], Field(strict=False)]


class ModeRequest(Strict):
    mode: ModeName


class MaskByNames(Strict):
    elements: list[MaskName] = Field(min_length=1, max_length=INTERFACE.num_elements,
                                     examples=[["root", "keypoints.torso"]])


class MaskByBits(Strict):
    bits: list[Annotated[int, Interval(ge=0, le=1), BeforeValidator(integral)]] = Field(
        min_length=INTERFACE.num_elements, max_length=INTERFACE.num_elements,
        description="one 0/1 per element, in GET /api/interface order")


class MaskPatch(Strict):
    changes: dict[MaskName, bool] = Field(min_length=1, max_length=INTERFACE.num_elements,
                                          examples=[{"joints.left_knee": True}])


class ClipGoal(Strict):
    clip: ClipName
    time: Seconds = 0.0


class TimeGoal(Strict):
    time: Seconds


class VRGoal(Strict):
    enabled: bool | None = None
    head: Target | None = None
    left_hand: Target | None = None
    right_hand: Target | None = None

    model_config = {"json_schema_extra": {"examples": [{"enabled": True, "head": [0.1, 0.0, 1.1]}]}}


class VelocityGoal(Strict):
    enabled: bool | None = None
    vx: float | None = Field(None, ge=-3.0, le=3.0, description="forward, m/s")
    vy: float | None = Field(None, ge=-2.0, le=2.0, description="left, m/s")
    yaw_rate: float | None = Field(None, ge=-3.0, le=3.0, description="rad/s")

    model_config = {"json_schema_extra": {"examples": [{"enabled": True, "vx": 0.5, "yaw_rate": 0.0}]}}


class BlendRequest(Strict):
    enabled: bool | None = None
    mode_a: ModeName | None = None
    mode_b: ModeName | None = None
    alpha: float | None = Field(None, ge=0.0, le=1.0, description="z = (1−α) μ(s, g⊙m_A) + α μ(s, g⊙m_B)")

    model_config = {"json_schema_extra": {"examples": [
        {"enabled": True, "mode_a": "root_only", "mode_b": "keypoints_only", "alpha": 0.5}]}}


class GuidanceRequest(Strict):
    lam: float = Field(ge=0.0, le=3.0, description="λ of the modulation z = (1+λ)μ(s,g) − λμ(s,∅)",
                       examples=[0.5])


@router.get("/api/interface")
def interface():
    return {"elements": [{"name": e.name, "start": e.start, "width": e.width} for e in INTERFACE.elements],
            "groups": INTERFACE.groups(), "goal_dim": INTERFACE.goal_dim,
            "modes": {m: INTERFACE.names_of(mask) for m, mask in MODES.items()}}


def _mask(studio, req) -> None:
    studio.session.set_mask(req.elements if isinstance(req, MaskByNames) else req.bits)


def _clip(studio, req: ClipGoal) -> None:
    studio.require_clips([req.clip])
    studio.session.set_clip(req.clip, req.time)


def _vr(studio, req: VRGoal) -> None:
    studio.session.set_vr(req.enabled, {n: list(getattr(req, n)) for n in VR_TARGETS if getattr(req, n) is not None})


command(router, "PUT", "/api/control/mode", "set_mode", lambda st, r: st.session.set_mode(r.mode), ModeRequest)
command(router, "PUT", "/api/control/mask", "set_mask", _mask, MaskByNames | MaskByBits)
command(router, "PATCH", "/api/control/mask", "patch_mask", lambda st, r: st.session.set_mask_bits(r.changes),
        MaskPatch)
command(router, "PUT", "/api/goals/clip", "goal_clip", _clip, ClipGoal, errors=(404,))
command(router, "PUT", "/api/goals/time", "goal_time", lambda st, r: st.session.seek(r.time), TimeGoal)
command(router, "PUT", "/api/goals/vr", "goal_vr", _vr, VRGoal)
command(router, "POST", "/api/goals/vr/snap", "goal_vr_snap", lambda st, _: st.session.snap_vr())
command(router, "PUT", "/api/goals/velocity", "goal_velocity",
        lambda st, r: st.session.set_velocity(r.enabled, r.vx, r.vy, r.yaw_rate), VelocityGoal)
command(router, "PUT", "/api/blend", "blend",
        lambda st, r: st.session.set_blend(r.enabled, r.mode_a, r.mode_b, r.alpha), BlendRequest)
command(router, "PUT", "/api/guidance", "guidance", lambda st, r: st.session.set_lambda(r.lam), GuidanceRequest)
