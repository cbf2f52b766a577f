"""Recording what the robot does: start, stop and keep (a clip in the project's npz format with the goals,
masks and latents that drove it), list, download as npz, CSV, BVH or mjlab's npz, add to the library as a
clip, delete."""

from __future__ import annotations

import asyncio
import time
from typing import Annotated, Literal

from fastapi import APIRouter, Query
from fastapi import Path as PathParam
from fastapi.responses import Response
from pydantic import Field

from studio.recording import MAX_FRAMES, MAX_RECORDINGS, NAME_PATTERN, RecordingError, bvh_bytes, csv_bytes, mjlab_bytes
from studio.routes.clips import ClipInfo, Deleted, clip_info
from studio.routes.common import READ, WRITE, Answer, Strict, StudioDep, answers, command

router = APIRouter(tags=["recordings"], responses=READ)
# Starting and stopping act on the one recording in progress, /api/recording: apart from the kept ones
# under /api/recordings/{name}, so that no action's path could also be a recording's name.
RecordingName = Annotated[str, PathParam(pattern=NAME_PATTERN, description="a name of GET /api/recordings")]
_MEDIA = {"npz": "application/octet-stream", "mjlab": "application/octet-stream", "csv": "text/csv",
          "bvh": "text/plain"}
_SUFFIX = {"mjlab": "mjlab.npz"}


class Recording(Answer):
    name: str
    frames: int
    fps: float
    seconds: float
    bytes: int


class Recordings(Answer):
    recording: dict | None = Field(description="the recording in progress (frames, seconds, full), or null")
    recordings: list[Recording]
    max_frames: int
    max_recordings: int


class StopRequest(Strict):
    name: str | None = Field(None, pattern=NAME_PATTERN, description="what to call it (default: recording-<time>)")


@router.get("/api/recordings", response_model=Recordings)
def recordings(studio: StudioDep):
    store = studio.recordings
    return {"recording": studio.session.snapshot()["recording"], "recordings": [store.info(n) for n in store.names()],
            "max_frames": MAX_FRAMES, "max_recordings": MAX_RECORDINGS}


command(router, "POST", "/api/recording/start", "start_recording", lambda st, _: st.session.start_recording(),
        errors=(409,))


@router.post("/api/recording/stop", status_code=201, response_model=Recording, responses={**WRITE, **answers(409)})
async def stop_recording(req: StopRequest, studio: StudioDep):
    """Stops the recording in progress and keeps it (409, still recording, if the name is taken or the
    folder is full)."""
    name = req.name or time.strftime("recording-%Y%m%d-%H%M%S")
    store = studio.recordings
    if store.path(name).exists():
        raise RecordingError(f"a recording named '{name}' already exists")
    if len(store.names()) >= MAX_RECORDINGS:
        raise RecordingError(f"{MAX_RECORDINGS} recordings are kept at most: delete one first")
    recorder = studio.session.stop_recording()
    return await asyncio.to_thread(store.save, recorder, name)  # compressing runs without the GIL


@router.get("/api/recordings/{name}", response_model=Recording, responses=answers(404, 422))
def recording(name: RecordingName, studio: StudioDep):
    return studio.recordings.info(name)


@router.get("/api/recordings/{name}/download", response_class=Response, responses={
    200: {"content": {"application/octet-stream": {}, "text/csv": {}, "text/plain": {}},
          "description": "npz: the project's clip format with goal, mask and latent per frame; csv: time, root "
                         "pose, 29 joint angles; bvh: the G1's skeleton, Y up, metres (Blender's defaults); "
                         "mjlab: the mjlab / BeyondMimic npz (30 bodies by forward kinematics)"},
    **answers(404, 422)})
async def download(name: RecordingName, studio: StudioDep,
                   format: Literal["npz", "csv", "bvh", "mjlab"] = Query("npz", description="npz, csv, bvh or mjlab")):
    store = studio.recordings
    if format == "npz":
        store.info(name)  # 404 before reading
        data = await asyncio.to_thread(store.path(name).read_bytes)
    else:
        clip, _ = await asyncio.to_thread(store.load, name)
        data = await asyncio.to_thread({"csv": csv_bytes, "bvh": bvh_bytes, "mjlab": mjlab_bytes}[format], clip)
    return Response(data, media_type=_MEDIA[format],
                    headers={"Content-Disposition": f'attachment; filename="{name}.{_SUFFIX.get(format, format)}"'})


@router.post("/api/recordings/{name}/to_library", status_code=201, response_model=ClipInfo,
             responses={**WRITE, **answers(404, 409, 429)})
async def to_library(name: RecordingName, studio: StudioDep):
    """The recording joins the library as an uploaded clip of the same name (tracked, replayed, given to a
    residual job), prepared off the loop like any upload."""
    store = studio.recordings
    store.info(name)
    if name in studio.session.read(lambda s: s.library.names):
        raise RecordingError(f"the library already has a clip named '{name}'")
    with studio.uploads.slot():
        data = await asyncio.to_thread(store.path(name).read_bytes)
        clip_name, _ = await studio.uploads.run(data, name, False)
    return studio.session.read(lambda s: clip_info(s, s.library.clip_index(clip_name)))


@router.delete("/api/recordings/{name}", response_model=Deleted, responses={**WRITE, **answers(404)})
def delete(name: RecordingName, studio: StudioDep):
    studio.recordings.delete(name)
    return {"deleted": name}
