"""The motion library: list and inspect clips, upload one (an npz in the project's or mjlab's layout, or
a BVH capture that is retargeted to the G1; ``studio.uploads`` prepares it off the control loop), delete
an uploaded one."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, File, HTTPException, UploadFile
from fastapi import Path as PathParam
from pydantic import Field

from bfm.motion.clip import ClipError
from studio.routes.clip_checks import MAX_UPLOAD_BYTES
from studio.routes.common import CLIP_NAME, READ, WRITE, Answer, NotFoundError, StudioDep, answers
from studio.session import ConflictError

router = APIRouter(tags=["clips"], responses=READ)
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")
TOO_LARGE = f"clip files are limited to {MAX_UPLOAD_BYTES // 2**20} MB"


class ClipInfo(Answer):
    name: str
    frames: int
    fps: float
    duration: float
    source: str
    uploaded: bool = Field(description="an uploaded clip, which DELETE /api/clips/{name} removes")


def clip_info(session, c: int) -> dict:
    """A clip's summary; call it under the session's lock (``session.read``)."""
    lib = session.library
    clip = lib.clips[c]
    return {"name": lib.names[c], "frames": clip.num_frames, "fps": clip.fps,
            "duration": round(float(lib.duration[c]), 3), "source": clip.source,
            "uploaded": lib.names[c] in session.uploaded}


def _details(session, name: str) -> dict | None:
    if name not in session.library.names:
        return None
    c = session.library.clip_index(name)
    clip = session.library.clips[c]
    heights = clip.root_pos[:, 2]
    return {**clip_info(session, c), "root_height": [round(float(heights.min()), 3), round(float(heights.max()), 3)],
            "distance_m": round(float(((clip.root_pos[-1, :2] - clip.root_pos[0, :2]) ** 2).sum() ** 0.5), 3)}


@router.get("/api/clips", response_model=list[ClipInfo])
def clips(studio: StudioDep):
    return studio.session.read(lambda s: [clip_info(s, c) for c in range(s.library.num_clips)])


@router.get("/api/clips/{name}", response_model=ClipInfo, responses=answers(404, 422))
def clip(name: Annotated[str, PathParam(pattern=CLIP_NAME)], studio: StudioDep):
    info = studio.session.read(lambda s: _details(s, name))
    if info is None:
        raise NotFoundError(f"no clip '{name}'")
    return info


async def _read_upload(file: UploadFile) -> bytes:
    data = await file.read(MAX_UPLOAD_BYTES + 1)
    if len(data) > MAX_UPLOAD_BYTES:
        raise HTTPException(413, TOO_LARGE)
    return data


def _stem(filename: str | None) -> str:
    stem = _UNSAFE.sub("_", Path(filename or "").stem).strip("._")[:80]
    if not stem:
        raise ClipError("the file name has no usable characters (letters, digits, '_', '.', '-')")
    return stem


@router.post("/api/clips", status_code=201, response_model=ClipInfo,
             responses={**WRITE, **answers(409, 413, 429)})
async def upload_clip(file: Annotated[UploadFile, File(description="an .npz clip or a .bvh capture")],
                      studio: StudioDep):
    """Prepared in a worker process, so the control loop keeps its rate; at most a few at once (429
    beyond), and the library's uploads are bounded in number and frames (409 when full)."""
    stem = _stem(file.filename)
    with studio.uploads.slot():
        data = await _read_upload(file)
        is_bvh = Path(file.filename or "").suffix.lower() == ".bvh"
        if stem in studio.session.read(lambda s: s.library.names):
            raise ConflictError(f"a clip named '{stem}' already exists")
        name, report = await studio.uploads.run(data, stem, is_bvh)
    info = studio.session.read(lambda s: clip_info(s, s.library.clip_index(name)))
    if report is not None:
        info["retarget_report"] = report
    return info


class Deleted(Answer):
    deleted: str


@router.delete("/api/clips/{name}", response_model=Deleted, responses={**WRITE, **answers(404, 409)})
def delete_clip(name: Annotated[str, PathParam(pattern=CLIP_NAME)], studio: StudioDep):
    """Only an uploaded clip (409 for a fetched one); the session moves to the first clip if it played it."""
    if name not in studio.session.read(lambda s: s.library.names):
        raise NotFoundError(f"no clip '{name}'")
    studio.uploads.delete(name)
    return {"deleted": name}
