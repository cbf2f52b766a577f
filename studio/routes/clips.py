"""The motion library: list and inspect clips, upload one (an npz in the project's or mjlab's layout, or
a BVH capture that is retargeted to the G1)."""

from __future__ import annotations

import asyncio
import re
import tempfile
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, File, HTTPException, Path as PathParam, UploadFile

from bfm.motion.clip import ClipError, load_clip
from studio.routes.clip_checks import MAX_UPLOAD_BYTES, check_bvh, check_clip, check_npz
from studio.routes.common import CLIP_NAME, READ, WRITE, NotFoundError, StudioDep, answers
from studio.session import ConflictError

router = APIRouter(tags=["clips"], responses=READ)
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")
TOO_LARGE = f"clip files are limited to {MAX_UPLOAD_BYTES // 2**20} MB"


def clip_info(session, c: int) -> dict:
    """A clip's summary; call it under the session's lock (``session.read``)."""
    lib = session.library
    clip = lib.clips[c]
    return {"name": lib.names[c], "frames": clip.num_frames, "fps": clip.fps,
            "duration": round(float(lib.duration[c]), 3), "source": clip.source}


def _details(session, name: str) -> dict | None:
    if name not in session.library.names:
        return None
    c = session.library.clip_index(name)
    clip = session.library.clips[c]
    heights = clip.root_pos[:, 2]
    return {**clip_info(session, c), "root_height": [round(float(heights.min()), 3), round(float(heights.max()), 3)],
            "distance_m": round(float(((clip.root_pos[-1, :2] - clip.root_pos[0, :2]) ** 2).sum() ** 0.5), 3)}


@router.get("/api/clips")
def clips(studio: StudioDep):
    return studio.session.read(lambda s: [clip_info(s, c) for c in range(s.library.num_clips)])


@router.get("/api/clips/{name}", responses=answers(404, 422))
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


def _parse(data: bytes, stem: str, is_bvh: bool, folder: Path):
    """The clip and, for a BVH capture, its retargeting report; ClipError for anything unusable."""
    if is_bvh:
        from bfm.retarget.pipeline import RetargetConfig, retarget_bvh

        check_bvh(data)
        clip, report = retarget_bvh(data, RetargetConfig(name=stem))
    else:
        with tempfile.TemporaryDirectory(dir=folder, prefix=".upload-") as tmp:
            path = Path(tmp) / f"{stem}.npz"  # named as uploaded: load_clip's messages name the clip by it
            path.write_bytes(data)
            check_npz(path)
            try:
                clip, report = load_clip(path), None
            except ClipError as exc:
                raise ClipError(str(exc).replace(f"file {path}", f"'{stem}'")) from None
    check_clip(clip)
    clip.name = stem
    return clip, report


@router.post("/api/clips", status_code=201, responses={**WRITE, **answers(409, 413)})
async def upload_clip(file: Annotated[UploadFile, File(description="an .npz clip or a .bvh capture")],
                      studio: StudioDep):
    stem = _stem(file.filename)
    data = await _read_upload(file)
    is_bvh = Path(file.filename or "").suffix.lower() == ".bvh"
    if stem in studio.session.read(lambda s: s.library.names):
        raise ConflictError(f"a clip named '{stem}' already exists")
    clip, report = await asyncio.to_thread(_parse, data, stem, is_bvh, studio.upload_dir)
    target = studio.upload_dir / f"{stem}.npz"
    if target.exists():
        raise ConflictError(f"a clip named '{stem}' already exists")
    clip.save(target)
    try:
        name = await asyncio.to_thread(studio.session.add_clip, target)
    except BaseException:
        target.unlink(missing_ok=True)
        raise
    info = studio.session.read(lambda s: clip_info(s, s.library.clip_index(name)))
    if report is not None:
        info["retarget_report"] = report.to_dict()
    return info
