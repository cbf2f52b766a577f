"""Background jobs: the kinds, submit one (its parameters checked against its kind, its clips and its
BFM resolved before anything is queued), list, inspect, follow (server-sent events), cancel, load."""

from __future__ import annotations

import asyncio
import functools
import json
import operator
from typing import Annotated, Literal

from fastapi import APIRouter, Body, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import PlainTextResponse, StreamingResponse
from pydantic import Field, create_model

from studio.job_kinds import JOB_KINDS, JobKindError, describe
from studio.jobs import ACTIVE, FINAL, JobError
from studio.policy import bfm_for_jobs
from studio.routes.checkpoints import find
from studio.routes.common import READ, WRITE, Answer, Snapshot, Strict, Studio, StudioDep, answers

router = APIRouter(tags=["jobs"], responses=READ)
MAX_ACTIVE = 8  # queued or running at once: a bound on what a client can pile up
JOB_ID = r"^[0-9]{8}-[0-9]{6}-[0-9a-f]{6}$"
JobId = Annotated[str, PathParam(pattern=JOB_ID, description="an id of GET /api/jobs")]
_EXAMPLE = {"kind": "imitation", "params": {"clips": ["<clip>"], "steps": 40, "batch": 16}}

_JOB_MODELS = [create_model(f"{kind.title()}Job", __base__=Strict, kind=(Literal[kind], ...), params=(spec.params, ...))
               for kind, spec in JOB_KINDS.items()]
# one tagged union over the registered kinds (X | Y | ... built from the list, as the kinds are data)
JobRequest = Annotated[functools.reduce(operator.or_, _JOB_MODELS), Field(discriminator="kind")]


class Job(Answer):
    """A job as the store holds it."""

    id: str
    kind: str
    params: dict
    status: Literal["queued", "running", "succeeded", "failed", "cancelled", "interrupted"]
    created: float
    started: float | None
    finished: float | None
    progress: float
    message: str
    attempts: int
    resume: bool
    result: dict | None
    error: str | None


def _checkpoint_path(studio: Studio, ref: str, field: str) -> str:
    entry = find(studio, ref)
    if entry.kind != "bfm":
        raise JobKindError(f"'{field}': checkpoint '{entry.id}' is a {entry.kind} checkpoint, not a BFM")
    return entry.path


def submit(studio: Studio, kind: str, params: dict) -> dict:
    """Queue a job whose clips exist and whose checkpoint is a listed BFM; 409 when the queue is full."""
    studio.require_clips(params.get("clips") or [])
    if kind == "residual":
        ref = params.get("bfm_checkpoint") or bfm_for_jobs(studio.session.policy, studio.checkpoints())
        if ref is None:
            raise JobError("residual fine-tuning needs a BFM: load one or put it under checkpoints/bfm/")
        params["bfm_checkpoint"] = _checkpoint_path(studio, ref, "bfm_checkpoint")
    if params.get("checkpoint_path"):
        params["checkpoint_path"] = _checkpoint_path(studio, params["checkpoint_path"], "checkpoint_path")
        params["checkpoint_kind"] = "bfm"
    elif "checkpoint_kind" in params:
        params["checkpoint_kind"] = None  # a kind without its checkpoint means goal space
    active = [j for j in studio.jobs.list() if j["status"] in ACTIVE]
    if len(active) >= MAX_ACTIVE:
        raise JobError(f"{len(active)} jobs are queued or running (at most {MAX_ACTIVE}): wait or cancel one")
    return studio.jobs.submit(kind, params)


@router.get("/api/jobs/kinds")
def job_kinds():
    return describe()


@router.get("/api/jobs", response_model=list[Job])
def list_jobs(studio: StudioDep):
    return studio.jobs.list()


@router.post("/api/jobs", status_code=201, response_model=Job, responses={**WRITE, **answers(404, 409)})
def submit_job(req: Annotated[JobRequest, Body(openapi_examples={"imitation": {"value": _EXAMPLE}})],
               studio: StudioDep):
    return submit(studio, req.kind, req.params.model_dump())


@router.get("/api/jobs/{job_id}", response_model=Job, responses=answers(404, 422))
def get_job(job_id: JobId, studio: StudioDep):
    return studio.jobs.get(job_id)


@router.get("/api/jobs/{job_id}/logs", response_class=PlainTextResponse, responses=answers(404, 422))
def job_logs(job_id: JobId, studio: StudioDep, lines: int = Query(200, ge=1, le=5000)):
    return studio.jobs.logs(job_id, lines)


@router.get("/api/jobs/{job_id}/curve", responses=answers(404, 422))
def job_curve(job_id: JobId, studio: StudioDep):
    return studio.jobs.curve(job_id)


@router.post("/api/jobs/{job_id}/cancel", response_model=Job, responses={**WRITE, **answers(404, 409)})
def cancel_job(job_id: JobId, studio: StudioDep):
    return studio.jobs.cancel(job_id)


@router.post("/api/jobs/{job_id}/load", response_model=Snapshot, responses={**WRITE, **answers(404, 409)})
def load_job_result(job_id: JobId, studio: StudioDep):
    job = studio.jobs.get(job_id)
    rows = [c for c in studio.jobs.checkpoints() if c["job_id"] == job_id]
    if job["status"] != "succeeded" or not rows:
        raise JobError(f"job {job_id} is {job['status']} and has registered no checkpoint to load")
    studio.session.load_checkpoint(rows[-1]["kind"], rows[-1]["path"])
    return studio.session.snapshot()


@router.get("/api/jobs/{job_id}/events", response_class=StreamingResponse,
            responses={200: {"content": {"text/event-stream": {}},
                             "description": "events `job` (status), `log` (one line each) and `end`"},
                       **answers(404, 422)})
async def job_events(job_id: JobId, request: Request, studio: StudioDep):
    jobs = studio.jobs
    jobs.get(job_id)  # 404 before the stream starts

    async def stream():
        last, sent_lines = None, 0
        while not await request.is_disconnected():
            job = await asyncio.to_thread(jobs.get, job_id)
            view = {k: job[k] for k in ("id", "status", "progress", "message", "error", "result")}
            if view != last:
                yield f"event: job\ndata: {json.dumps(view)}\n\n"
                last = view
            lines = (await asyncio.to_thread(jobs.logs, job_id, 5000)).splitlines()
            if len(lines) < sent_lines:
                sent_lines = 0
            for line in lines[sent_lines:]:
                yield f"event: log\ndata: {json.dumps(line)}\n\n"
            sent_lines = len(lines)
            if job["status"] in FINAL:
                yield "event: end\ndata: {}\n\n"
                return
            await asyncio.sleep(0.5)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
