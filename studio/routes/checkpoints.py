"""Checkpoints found under the checkpoint folder or registered by finished jobs; load one into the
session, or unload it."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import Field

from studio.policy import CheckpointEntry, preferred
from studio.routes.common import READ, NotFoundError, Strict, Studio, StudioDep, command

router = APIRouter(tags=["checkpoints"], responses=READ)


class LoadRequest(Strict):
    id: str = Field(min_length=1, max_length=200, description="an id of GET /api/checkpoints",
                    examples=["bfm/latest"])


def find(studio: Studio, ref: str) -> CheckpointEntry:
    """A listed checkpoint by its id or its path: never an arbitrary file."""
    entry = next((e for e in studio.checkpoints() if ref in (e.id, e.path)), None)
    if entry is None:
        raise NotFoundError(f"no checkpoint '{ref}'; see GET /api/checkpoints")
    return entry


@router.get("/api/checkpoints")
def checkpoints(studio: StudioDep):
    entries = studio.checkpoints()
    best = preferred(entries)
    return {"loaded": studio.session.snapshot()["policy"], "preferred": best.id if best else None,
            "checkpoints": [e.__dict__ for e in entries], "folder": str(studio.checkpoint_root)}


def _load(studio: Studio, req: LoadRequest) -> None:
    entry = find(studio, req.id)
    studio.session.load_checkpoint(entry.kind, entry.path)


command(router, "POST", "/api/checkpoints/load", "load_checkpoint", _load, LoadRequest, errors=(404, 409))
command(router, "POST", "/api/checkpoints/unload", "unload_checkpoint", lambda st, _: st.session.unload_checkpoint())
