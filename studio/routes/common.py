"""What every router shares: the studio's objects as one dependency, the strict request base and the
documented error answers."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Literal

from fastapi import Depends, Request
from pydantic import BaseModel, ConfigDict, Field

from studio.job_kinds import Int
from studio.jobs import JobManager
from studio.policy import CheckpointEntry, scan_checkpoints
from studio.recording import RecordingStore
from studio.session import Session
from studio.uploads import Uploads

__all__ = ["Int"]
CLIP_NAME = r"^[A-Za-z0-9_.-]{1,80}$"
ClipName = Annotated[str, Field(pattern=CLIP_NAME, description="a clip of GET /api/clips")]


class NotFoundError(LookupError):
    """A named clip, job or checkpoint that does not exist (404)."""


@dataclasses.dataclass
class Studio:
    """The objects the routes act on; the routes themselves keep nothing."""

    session: Session
    jobs: JobManager
    checkpoint_root: Path
    upload_dir: Path
    eval_dirs: list[Path]
    urls: dict
    uploads: Uploads
    recordings: RecordingStore

    def checkpoints(self) -> list[CheckpointEntry]:
        return scan_checkpoints(self.checkpoint_root, self.jobs.checkpoints())

    def require_clips(self, names: list[str]) -> None:
        known = self.session.read(lambda s: set(s.library.names))
        unknown = sorted(set(names) - known)
        if unknown:
            raise NotFoundError(f"unknown clips {unknown[:5]}; see GET /api/clips")


def _studio(request: Request) -> Studio:
    return request.app.state.studio


StudioDep = Annotated[Studio, Depends(_studio)]


class Strict(BaseModel):
    """Request bodies: no unknown fields, no coercion ("0.5", false or 0 where a number or a boolean is
    due), and only finite numbers."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class Answer(BaseModel):
    model_config = ConfigDict(extra="allow")  # the schema names what a client relies on; more may come


class PolicyState(Answer):
    kind: str
    path: str | None
    label: str
    latent: bool
    clips: list[str] = Field([], description="the clips the model learned, as its file names them "
                                             "(a residual policy: the clip it performs)")


class Snapshot(Answer):
    """The session as every command leaves it (``Session.snapshot``)."""

    paused: bool
    speed: float
    ticks: int
    version: int
    clip: str
    time: float
    duration: float
    policy: PolicyState
    notice: str
    mode: str
    mode_label: str = Field(description="the mode, or the composition of two while composing")
    on_clip: bool = Field(description="whether a clip plays underneath (not in modes driven by commands alone)")
    on_fall: Literal["clip", "stand", "pause"]
    mask: list[str]
    vr: dict
    velocity: dict
    blend: dict
    # "lambda" is a Python keyword: the field keeps the name by its alias.
    lam: dict = Field(alias="lambda")
    latent_note: str
    latent: list[float | None] | None
    metrics: dict
    last_event: dict | None
    falls: int
    robot: dict = Field(description="measured motion in the heading frame: vx, vy (m/s), yaw_rate (rad/s), speed")
    recording: dict | None = Field(description="the recording in progress (frames, seconds, full), or null")
    sequence: dict = Field(description="segments loaded, and where a playing one is (or null)")


class FieldProblem(BaseModel):
    loc: list[str | int]
    msg: str


class Problem(BaseModel):
    """Every refusal: what was wrong and, for a request that failed validation, each field's problem."""

    detail: str
    errors: list[FieldProblem] | None = None
    error_id: str | None = Field(None, description="set on 500: the id under which the server logged it")


def answers(*statuses: int) -> dict:
    """OpenAPI ``responses`` for these error statuses, each a JSON Problem (also where the success is text,
    an image or a stream; ``studio.api`` puts Problem into the schema's components)."""
    body = {"application/json": {"schema": {"$ref": "#/components/schemas/Problem"}}}
    return {s: {"description": _MEANING[s], "content": body} for s in statuses}


def problem_schemas() -> dict:
    """Problem and FieldProblem as OpenAPI components."""
    schema = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
    return {**schema.pop("$defs"), "Problem": schema}


_MEANING = {
    400: "a malformed request", 401: "a state-changing request without the studio's token",
    403: "a Host or Origin that is not this server's", 404: "no such clip, job or checkpoint",
    409: "valid, but not in the current state", 413: "the upload is too large",
    429: "too many uploads at once: try again shortly",
    422: "a field is missing, of the wrong type or out of its range", 500: "a server fault, logged under error_id",
}
READ = answers(403, 500)  # any operation
WRITE = answers(400, 401, 403, 422, 500)  # any state-changing operation


def command(router, method: str, path: str, name: str, act, body=None, errors: tuple[int, ...] = ()) -> None:
    """A route that changes the session through ``act(studio, request)`` and answers with its snapshot:
    most routes are this, so each is declared in one line of what it calls."""
    if body is None:
        def endpoint(studio: StudioDep):
            act(studio, None)
            return studio.session.snapshot()
    else:
        def endpoint(req, studio: StudioDep):
            act(studio, req)
            return studio.session.snapshot()
        endpoint.__annotations__ = {"req": body, "studio": StudioDep}
    router.add_api_route(path, endpoint, methods=[method], name=name, response_model=Snapshot,
                         response_model_by_alias=True, responses={**WRITE, **answers(*errors)})
