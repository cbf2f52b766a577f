"""The REST API: a thin FastAPI adapter over the session and the job manager (OpenAPI at /docs).

Request models check shapes and ranges; the session and the job manager check the rest (names of
clips, modes, mask elements) and raise typed errors that become 4xx answers. A refused request changes
nothing. Static pages of ``studio_web/`` are served at ``/`` and ``/web/``.
"""

from __future__ import annotations

import asyncio
import json
import math
import re
import tempfile
import time
from pathlib import Path
from typing import Annotated, Literal

from fastapi import FastAPI, File, HTTPException, Request, UploadFile
from fastapi.encoders import jsonable_encoder
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, RedirectResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bfm.interface import INTERFACE, MaskError
from bfm.motion.clip import ClipError, load_clip
from studio import latents
from studio.control import MODE_PATTERNS, MODES, VR_TARGETS
from studio.job_kinds import JobKindError, describe
from studio.jobs import FINAL, JobError, JobManager
from studio.policy import CheckpointError, bfm_for_jobs, preferred, scan_checkpoints
from studio.session import ConflictError, Session, SessionError

WEB_DIR = Path(__file__).resolve().parents[1] / "studio_web"
MAX_UPLOAD_BYTES = 20 * 1024 * 1024
_SAFE_NAME = re.compile(r"[^A-Za-z0-9_.-]+")

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
ModeName = Literal[tuple(MODES)]  # type: ignore[valid-type]


def _finite(value):
    """JSON has no NaN or infinity: they become null (a metric that is undefined, e.g. no episode ended)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


class SafeJSONResponse(JSONResponse):
    def render(self, content) -> bytes:
        return super().render(_finite(jsonable_encoder(content)))


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ResetRequest(Strict):
    clip: str | None = None
    time: float | None = Field(None, ge=0.0, le=3600.0)


class PauseRequest(Strict):
    paused: bool


class SpeedRequest(Strict):
    speed: float = Field(ge=0.0, le=4.0)


class StepRequest(Strict):
    steps: int = Field(1, ge=1, le=500)


class ModeRequest(Strict):
    mode: ModeName


class MaskRequest(Strict):
    elements: list[str] | None = Field(None, max_length=INTERFACE.num_elements)
    bits: list[int] | None = Field(None, min_length=INTERFACE.num_elements, max_length=INTERFACE.num_elements)

    @model_validator(mode="after")
    def one_of(self):
        if (self.elements is None) == (self.bits is None):
            raise ValueError("give exactly one of 'elements' (names) or 'bits' (one 0/1 per element)")
        return self


class MaskPatch(Strict):
    changes: dict[str, bool] = Field(min_length=1, max_length=INTERFACE.num_elements)


class ClipGoal(Strict):
    clip: str
    time: float = Field(0.0, ge=0.0, le=3600.0)


class TimeGoal(Strict):
    time: float = Field(ge=0.0, le=3600.0)


def _in_reach(v: list[float] | None) -> list[float] | None:
    if v is not None and (max(abs(x) for x in v[:2]) > 100.0 or not -0.5 <= v[2] <= 3.0):
        raise ValueError("VR targets must lie within 100 m horizontally and between -0.5 and 3 m high")
    return v


class VRGoal(Strict):
    enabled: bool | None = None
    head: Vec3 | None = None
    left_hand: Vec3 | None = None
    right_hand: Vec3 | None = None

    @model_validator(mode="after")
    def reach(self):
        for name in VR_TARGETS:
            _in_reach(getattr(self, name))
        return self


class VelocityGoal(Strict):
    enabled: bool | None = None
    vx: float | None = Field(None, ge=-3.0, le=3.0)
    vy: float | None = Field(None, ge=-2.0, le=2.0)
    yaw_rate: float | None = Field(None, ge=-3.0, le=3.0)


class BlendRequest(Strict):
    enabled: bool | None = None
    mode_a: ModeName | None = None
    mode_b: ModeName | None = None
    alpha: float | None = Field(None, ge=0.0, le=1.0)


class GuidanceRequest(Strict):
    lam: float = Field(ge=0.0, le=3.0, description="λ of the modulation z = (1+λ)μ(s,g) − λμ(s,∅)")


class RolloutRequest(Strict):
    clips: list[str] = Field(min_length=1, max_length=16)
    seconds: float = Field(2.0, gt=0.0, le=20.0)
    mode: ModeName | None = None
    mask: list[str] | None = None
    blend: BlendRequest | None = None
    lam: float | None = Field(None, ge=0.0, le=3.0)
    save: bool = Field(False, description="also keep the result as an evaluation table")


class LoadRequest(Strict):
    id: str


class JobRequest(Strict):
    kind: str
    params: dict = Field(default_factory=dict)


class TsneRequest(Strict):
    clips: list[str] | None = Field(None, min_length=1, max_length=16)
    seconds: float = Field(4.0, gt=0.0, le=30.0)
    stride: int = Field(2, ge=1, le=50)
    perplexity: float = Field(30.0, gt=1.0, le=100.0)


def create_app(session: Session, jobs: JobManager, checkpoint_root: Path, upload_dir: Path,
               eval_dirs: list[Path], urls: dict | None = None) -> FastAPI:
    app = FastAPI(title="BFM Studio", version="0.1.0", default_response_class=SafeJSONResponse,
                  description="Steer the G1 Behavior Foundation Model: session, control, goals, blend and λ, "
                              "rollouts, clips, checkpoints, t-SNE and jobs.")
    upload_dir.mkdir(parents=True, exist_ok=True)
    evaluations_dir = eval_dirs[0]

    @app.middleware("http")
    async def refuse_large_uploads(request: Request, call_next):
        # Before the multipart body is read and spooled anywhere: a declared size over the limit is refused.
        if request.method == "POST" and request.url.path == "/api/clips":
            declared = request.headers.get("content-length")
            if declared is not None and declared.isdigit() and int(declared) > MAX_UPLOAD_BYTES + 64 * 1024:
                return JSONResponse(status_code=413, content={
                    "detail": f"clip files are limited to {MAX_UPLOAD_BYTES // (1024 * 1024)} MB"})
        return await call_next(request)
    urls = urls if urls is not None else {}

    # --- errors -----------------------------------------------------------------------------------
    def error(status: int):
        async def handler(request: Request, exc: Exception):
            message = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
            return JSONResponse(status_code=status, content={"detail": message})
        return handler

    for exc_type, status in ((MaskError, 422), (JobKindError, 422), (ClipError, 422), (CheckpointError, 400),
                             (ConflictError, 409), (JobError, 409), (SessionError, 400), (KeyError, 404)):
        app.add_exception_handler(exc_type, error(status))

    # --- pages ------------------------------------------------------------------------------------
    @app.get("/", include_in_schema=False)
    def index():
        return RedirectResponse("/web/index.html")

    if WEB_DIR.is_dir():
        app.mount("/web", StaticFiles(directory=WEB_DIR), name="web")

    @app.get("/api/health")
    def health():
        return {"ok": True}

    @app.get("/api/info")
    def info():
        return {"urls": urls, "modes": MODE_PATTERNS, "vr_targets": list(VR_TARGETS)}

    # --- session ----------------------------------------------------------------------------------
    @app.get("/api/session")
    def get_session():
        return session.snapshot()

    @app.post("/api/session/reset")
    def reset(req: ResetRequest):
        session.reset(req.clip, req.time)
        return session.snapshot()

    @app.post("/api/session/pause")
    def pause(req: PauseRequest):
        session.set_paused(req.paused)
        return session.snapshot()

    @app.put("/api/session/speed")
    def speed(req: SpeedRequest):
        session.set_speed(req.speed)
        return session.snapshot()

    @app.post("/api/session/step")
    def step(req: StepRequest):
        return session.step(req.steps)

    @app.get("/api/session/stats")
    def stats():
        return session.stats()

    @app.post("/api/session/stats/clear")
    def clear_stats():
        session.clear_stats()
        return session.stats()

    @app.get("/api/session/events")
    def events(limit: int = 50):
        with session.lock:
            return list(session.events)[-max(1, min(limit, 200)):]

    @app.get("/api/session/metrics")
    def metrics():
        with session.lock:
            return list(session.metrics)

    # --- control and goals ------------------------------------------------------------------------
    @app.get("/api/interface")
    def interface():
        return {"elements": [{"name": e.name, "start": e.start, "width": e.width} for e in INTERFACE.elements],
                "groups": INTERFACE.groups(), "goal_dim": INTERFACE.goal_dim,
                "modes": {m: INTERFACE.names_of(mask) for m, mask in MODES.items()}}

    @app.put("/api/control/mode")
    def set_mode(req: ModeRequest):
        session.set_mode(req.mode)
        return session.snapshot()

    @app.put("/api/control/mask")
    def set_mask(req: MaskRequest):
        session.set_mask(req.elements if req.elements is not None else req.bits)
        return session.snapshot()

    @app.patch("/api/control/mask")
    def patch_mask(req: MaskPatch):
        session.set_mask_bits(req.changes)
        return session.snapshot()

    @app.put("/api/goals/clip")
    def goal_clip(req: ClipGoal):
        session.set_clip(req.clip, req.time)
        return session.snapshot()

    @app.put("/api/goals/time")
    def goal_time(req: TimeGoal):
        session.seek(req.time)
        return session.snapshot()

    @app.put("/api/goals/vr")
    def goal_vr(req: VRGoal):
        targets = {n: getattr(req, n) for n in VR_TARGETS if getattr(req, n) is not None}
        session.set_vr(req.enabled, targets)
        return session.snapshot()

    @app.post("/api/goals/vr/snap")
    def goal_vr_snap():
        session.snap_vr()
        return session.snapshot()

    @app.put("/api/goals/velocity")
    def goal_velocity(req: VelocityGoal):
        session.set_velocity(req.enabled, req.vx, req.vy, req.yaw_rate)
        return session.snapshot()

    @app.put("/api/blend")
    def blend(req: BlendRequest):
        session.set_blend(req.enabled, req.mode_a, req.mode_b, req.alpha)
        return session.snapshot()

    @app.put("/api/guidance")
    def guidance(req: GuidanceRequest):
        session.set_lambda(req.lam)
        return session.snapshot()

    # --- rollouts and evaluations -----------------------------------------------------------------
    @app.post("/api/rollouts")
    def rollouts(req: RolloutRequest):
        if req.mask is not None:
            INTERFACE.select(req.mask)  # unknown names -> 422 before any work
        result = session.rollout(req.clips, req.seconds, req.mode, req.mask,
                                 req.blend.model_dump(exclude_none=True) if req.blend else None, req.lam)
        if req.save:
            evaluations_dir.mkdir(parents=True, exist_ok=True)
            stamp = time.strftime("%Y%m%d-%H%M%S")
            name = f"rollout-{stamp}-{int(time.time() * 1000) % 1000:03d}.json"
            table = {"title": f"{result['policy']}, mode {result['mode']}, {req.seconds:g} s", "created": time.time(),
                     **result}
            (evaluations_dir / name).write_text(json.dumps(table, indent=1))
            result["saved"] = name
        return result

    @app.get("/api/evaluations")
    def evaluations():
        tables = []
        for folder in eval_dirs:
            for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
                try:
                    tables.append({"name": path.name, "folder": str(folder), "modified": path.stat().st_mtime,
                                   "content": json.loads(path.read_text())})
                except (OSError, ValueError):
                    continue
        tables.sort(key=lambda t: t["modified"], reverse=True)
        return tables[:20]

    # --- clips ------------------------------------------------------------------------------------
    def clip_info(c: int) -> dict:
        lib = session.library
        clip = lib.clips[c]
        return {"name": lib.names[c], "frames": clip.num_frames, "fps": clip.fps,
                "duration": round(float(lib.duration[c]), 3), "source": clip.source}

    @app.get("/api/clips")
    def clips():
        with session.lock:
            return [clip_info(c) for c in range(session.library.num_clips)]

    @app.get("/api/clips/{name}")
    def clip(name: str):
        with session.lock:
            if name not in session.library.names:
                raise KeyError(f"no clip '{name}'")
            c = session.library.clip_index(name)
            info = clip_info(c)
            clip = session.library.clips[c]
            heights = clip.root_pos[:, 2]
            info["root_height"] = [round(float(heights.min()), 3), round(float(heights.max()), 3)]
            info["distance_m"] = round(float(((clip.root_pos[-1, :2] - clip.root_pos[0, :2]) ** 2).sum() ** 0.5), 3)
            return info

    @app.post("/api/clips", status_code=201)
    async def upload_clip(file: Annotated[UploadFile, File()]):
        stem = _SAFE_NAME.sub("_", Path(file.filename or "clip").stem).strip("._")[:80]
        if not stem:
            raise HTTPException(422, "the file name has no usable characters")
        is_bvh = Path(file.filename or "").suffix.lower() == ".bvh"
        suffix = ".bvh" if is_bvh else ".npz"
        with tempfile.NamedTemporaryFile(dir=upload_dir, prefix=".upload-", suffix=suffix, delete=False) as tmp:
            size = 0
            while chunk := await file.read(1 << 16):
                size += len(chunk)
                if size > MAX_UPLOAD_BYTES:
                    tmp.close()
                    Path(tmp.name).unlink(missing_ok=True)
                    raise HTTPException(413, f"clip files are limited to {MAX_UPLOAD_BYTES // (1024 * 1024)} MB")
                tmp.write(chunk)
        tmp_path = Path(tmp.name)
        report = None
        try:
            if is_bvh:
                # A human capture: the two-stage retargeting to the G1 (seconds per thousand frames).
                from bfm.retarget.pipeline import RetargetConfig, retarget_bvh

                clip, report = await asyncio.to_thread(retarget_bvh, tmp_path, RetargetConfig(name=stem))
            else:
                clip = load_clip(tmp_path)
            clip.name = stem
            target = (upload_dir / f"{stem}.npz").resolve()
            if target.parent != upload_dir.resolve():
                raise HTTPException(422, "bad file name")
            if target.exists() or stem in session.library.names:
                raise HTTPException(409, f"a clip named '{stem}' already exists")
            clip.save(target)
        finally:
            tmp_path.unlink(missing_ok=True)
        try:
            name = await asyncio.to_thread(session.add_clip, target)
        except Exception:
            target.unlink(missing_ok=True)
            raise
        with session.lock:
            info = clip_info(session.library.clip_index(name))
        if report is not None:
            info["retarget_report"] = report.to_dict()
        return info

    # --- checkpoints ------------------------------------------------------------------------------
    def all_checkpoints():
        return scan_checkpoints(checkpoint_root, jobs.checkpoints())

    @app.get("/api/checkpoints")
    def checkpoints():
        entries = all_checkpoints()
        best = preferred(entries)
        return {"loaded": session.snapshot()["policy"], "preferred": best.id if best else None,
                "checkpoints": [e.__dict__ for e in entries], "folder": str(checkpoint_root)}

    @app.post("/api/checkpoints/load")
    def load_checkpoint(req: LoadRequest):
        entry = next((e for e in all_checkpoints() if e.id == req.id), None)
        if entry is None:
            raise KeyError(f"no checkpoint '{req.id}'; see GET /api/checkpoints")
        session.load_checkpoint(entry.kind, entry.path)
        return session.snapshot()

    @app.post("/api/checkpoints/unload")
    def unload_checkpoint():
        session.unload_checkpoint()
        return session.snapshot()

    # --- t-SNE ------------------------------------------------------------------------------------
    @app.post("/api/tsne", status_code=202)
    def tsne(req: TsneRequest):
        snap = session.snapshot()
        params = req.model_dump()
        params["clips"] = req.clips or session.library.names[:5]
        if snap["policy"]["latent"]:
            params["checkpoint_kind"], params["checkpoint_path"] = snap["policy"]["kind"], snap["policy"]["path"]
        return jobs.submit("tsne", params)

    @app.get("/api/tsne")
    def get_tsne():
        return latents.live_view(jobs, session)

    @app.get("/api/tsne/figure.png")
    def tsne_figure():
        found = latents.latest_result(jobs)
        if found is None or not Path(found[0]["result"].get("figure", "")).is_file():
            raise KeyError("no t-SNE figure yet: POST /api/tsne")
        return FileResponse(found[0]["result"]["figure"], media_type="image/png")

    # --- jobs -------------------------------------------------------------------------------------
    @app.get("/api/jobs/kinds")
    def job_kinds():
        return describe()

    @app.get("/api/jobs")
    def list_jobs():
        return jobs.list()

    @app.post("/api/jobs", status_code=201)
    def submit_job(req: JobRequest):
        unknown = [c for c in req.params.get("clips", []) or [] if isinstance(c, str)
                   and c not in session.library.names]
        if unknown:
            raise SessionError(f"unknown clips {unknown}; clips are {session.library.names}")
        params = dict(req.params)
        if req.kind == "residual" and params.get("bfm_checkpoint") is None:
            params["bfm_checkpoint"] = bfm_for_jobs(session.policy, all_checkpoints())
            if params["bfm_checkpoint"] is None:
                raise JobKindError("residual fine-tuning needs a BFM: load one or put it under checkpoints/bfm/")
        return jobs.submit(req.kind, params)

    @app.get("/api/jobs/{job_id}")
    def get_job(job_id: str):
        return jobs.get(job_id)

    @app.get("/api/jobs/{job_id}/logs", response_class=PlainTextResponse)
    def job_logs(job_id: str, lines: int = 200):
        return jobs.logs(job_id, max(1, min(lines, 5000)))

    @app.get("/api/jobs/{job_id}/curve")
    def job_curve(job_id: str):
        return jobs.curve(job_id)

    @app.post("/api/jobs/{job_id}/cancel")
    def cancel_job(job_id: str):
        return jobs.cancel(job_id)

    @app.post("/api/jobs/{job_id}/load")
    def load_job_result(job_id: str):
        job = jobs.get(job_id)
        rows = [c for c in jobs.checkpoints() if c["job_id"] == job_id]
        if job["status"] != "succeeded" or not rows:
            raise JobError(f"job {job_id} is {job['status']} and has registered no checkpoint to load")
        session.load_checkpoint(rows[-1]["kind"], rows[-1]["path"])
        return session.snapshot()

    @app.get("/api/jobs/{job_id}/events")
    async def job_events(job_id: str, request: Request):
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

    return app
