"""What was learned for a clip: the residual policies (trained on the frozen BFM by a ``residual`` job,
or put under the checkpoint folder) whose card names the clip, and performing the clip with one of them."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter
from fastapi import Path as PathParam
from pydantic import Field

from studio.policy import residuals_for
from studio.routes.checkpoints import find
from studio.routes.common import CLIP_NAME, READ, WRITE, Answer, Snapshot, Strict, Studio, StudioDep, answers

router = APIRouter(tags=["residuals"], responses=READ)


class NotLearned(ValueError):
    """A policy that is not a residual policy of the clip (422)."""


Clip = Annotated[str, PathParam(pattern=CLIP_NAME, description="a clip of GET /api/clips")]


class ResidualPolicy(Answer):
    """A residual policy that learned the clip."""

    id: str = Field(description="its id in GET /api/checkpoints (job/<id> for a job's result)")
    clips: list[str] = Field(description="the clips it learned")
    source: str = Field(description="'folder', or 'job:<id>' for the job that trained it")
    modified: float
    loaded: bool = Field(description="whether it drives the session now")


class PerformRequest(Strict):
    policy: str = Field(min_length=1, max_length=200, description="an id of GET /api/clips/{name}/residuals",
                        examples=["job/20250101-120000-abcdef"])


def _listed(studio: Studio, name: str) -> list[dict]:
    studio.require_clips([name])
    loaded = studio.session.read(lambda s: s.policy.path)
    return [{"id": e.id, "clips": list(e.clips), "source": e.source, "modified": e.modified,
             "loaded": e.path == loaded} for e in residuals_for(studio.checkpoints(), name)]


@router.get("/api/clips/{name}/residuals", response_model=list[ResidualPolicy], responses=answers(404, 422))
def residual_policies(name: Clip, studio: StudioDep):
    """Newest first; an empty list until a residual job on this clip has finished."""
    return _listed(studio, name)


@router.post("/api/clips/{name}/perform", response_model=Snapshot, response_model_by_alias=True,
             responses={**WRITE, **answers(404, 409)})
def perform(name: Clip, req: PerformRequest, studio: StudioDep):
    """Load the residual policy and play the clip from its start with it (BFM + residual tracking it)."""
    studio.require_clips([name])
    entry = find(studio, req.policy)
    if entry.kind != "residual":
        raise NotLearned(f"'policy': checkpoint '{entry.id}' is a {entry.kind} checkpoint, not a residual policy")
    if name not in entry.clips:
        raise NotLearned(f"'policy': '{entry.id}' learned {list(entry.clips)[:5]}, not '{name}'")
    studio.session.perform(name, entry.kind, entry.path)
    return studio.session.snapshot()
