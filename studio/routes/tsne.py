"""t-SNE of the BFM's latents (or of goals, with no BFM): compute one as a job, read the latest with the
live session's point on it, or its figure."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse
from pydantic import Field

from studio import latents
from studio.routes.common import READ, WRITE, ClipName, Int, NotFoundError, Strict, StudioDep, answers
from studio.routes.jobs import Job, submit

router = APIRouter(tags=["t-SNE"], responses=READ)


class TsneRequest(Strict):
    clips: list[ClipName] | None = Field(None, min_length=1, max_length=16,
                                         description="default: the library's first five clips")
    seconds: float = Field(4.0, gt=0.0, le=30.0, description="seconds of each clip to sample")
    stride: Int = Field(2, ge=1, le=50, description="control steps between samples")
    perplexity: float = Field(30.0, gt=1.0, le=100.0)

    model_config = {"json_schema_extra": {"examples": [{"clips": ["<clip>"], "seconds": 1.0, "stride": 2}]}}


@router.post("/api/tsne", status_code=202, response_model=Job, responses={**WRITE, **answers(404, 409)})
def tsne(req: TsneRequest, studio: StudioDep):
    params = req.model_dump()
    params["clips"] = req.clips or studio.session.read(lambda s: s.library.names[:5])
    policy = studio.session.snapshot()["policy"]
    if policy["latent"]:
        params["checkpoint_kind"], params["checkpoint_path"] = policy["kind"], policy["path"]
    return submit(studio, "tsne", params)


@router.get("/api/tsne")
def get_tsne(studio: StudioDep):
    return latents.live_view(studio.jobs, studio.session)


@router.get("/api/tsne/figure.png", response_class=FileResponse,
            responses={200: {"content": {"image/png": {}}, "description": "the latest t-SNE figure"},
                       **answers(404)})
def tsne_figure(studio: StudioDep):
    found = latents.latest_result(studio.jobs)
    if found is None or not Path(found[0]["result"].get("figure", "")).is_file():
        raise NotFoundError("no t-SNE figure yet: POST /api/tsne")
    return FileResponse(found[0]["result"]["figure"], media_type="image/png")
