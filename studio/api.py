"""The REST API: a thin FastAPI adapter over the session and the job manager (OpenAPI at /docs).

The routes live by area in ``studio/routes/``; this puts them together with what guards them (Host,
Origin and token checks, the upload size limit), how errors are answered, the offline Swagger UI and the
static pages of ``studio_web/`` at ``/`` and ``/web/``. Request models check types and ranges at the
boundary; the session and the job manager check the rest and raise typed errors that become 4xx answers.
A refused request changes nothing.
"""

from __future__ import annotations

import json
import math
from importlib import resources
from pathlib import Path

from fastapi import FastAPI
from fastapi.encoders import jsonable_encoder
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from studio.jobs import JobManager
from studio.recording import RecordingStore
from studio.routes import checkpoints, clips, control, errors, jobs, recordings, residuals, sequence, session, tsne
from studio.routes.clip_checks import MAX_UPLOAD_BYTES
from studio.routes.common import Studio, problem_schemas
from studio.routes.guard import Guard
from studio.session import Session
from studio.uploads import Uploads

WEB_DIR = Path(__file__).resolve().parents[1] / "studio_web"
ROUTERS = (session.router, control.router, sequence.router, clips.router, residuals.router, recordings.router,
           checkpoints.router, tsne.router, jobs.router)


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


class UploadLimit:
    """ASGI middleware: a clip upload whose declared size is over the limit is refused before its body is
    read and spooled anywhere."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["method"] == "POST" and scope["path"] == "/api/clips":
            declared = dict(scope["headers"]).get(b"content-length", b"")
            if declared.isdigit() and int(declared) > MAX_UPLOAD_BYTES + 64 * 1024:
                return await JSONResponse(status_code=413, content={"detail": clips.TOO_LARGE})(scope, receive, send)
        await self.app(scope, receive, send)


def _with_examples(app: FastAPI, clip: str):
    """The schema, its examples naming a clip this studio has (so /docs' "Try it out" works as shown)."""
    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = FastAPI.openapi(app)
            schema.setdefault("components", {}).setdefault("schemas", {}).update(problem_schemas())
            app.openapi_schema = json.loads(json.dumps(schema).replace('"<clip>"', json.dumps(clip)))
        return app.openapi_schema
    return openapi


def _offline_docs(app: FastAPI) -> None:
    """Swagger UI from the installed ``fastapi_offline`` package: the studio runs without internet."""
    static = resources.files("fastapi_offline") / "static"
    app.mount("/docs-static", StaticFiles(directory=str(static)), name="docs-static")

    @app.get("/docs", include_in_schema=False)
    def docs():
        return get_swagger_ui_html(openapi_url="/openapi.json", title="BFM Studio API",
                                   swagger_js_url="/docs-static/swagger-ui-bundle.js",
                                   swagger_css_url="/docs-static/swagger-ui.css",
                                   swagger_favicon_url="/docs-static/favicon.png")


def create_app(session: Session, jobs: JobManager, checkpoint_root: Path, upload_dir: Path,
               eval_dirs: list[Path], urls: dict | None = None, hosts: set[str] | None = None,
               token: str | None = None, recordings: RecordingStore | None = None) -> FastAPI:
    """``hosts``: the Host values this server answers to (None: any); ``token``: what state-changing
    requests must carry (None: nothing); ``recordings``: where recordings are kept (default: beside the
    uploaded clips' folder)."""
    app = FastAPI(title="BFM Studio", version="0.1.0", default_response_class=SafeJSONResponse,
                  docs_url=None, redoc_url=None,
                  description="Steer the G1 Behavior Foundation Model: session, control, goals, blend and λ, "
                              "rollouts, clips, checkpoints, t-SNE and jobs.")
    upload_dir.mkdir(parents=True, exist_ok=True)
    recordings = recordings or RecordingStore(upload_dir.parent / "recordings")
    app.state.studio = Studio(session, jobs, checkpoint_root, upload_dir, eval_dirs, urls if urls is not None else {},
                              Uploads(session, upload_dir), recordings)
    for router in ROUTERS:
        app.include_router(router)
    errors.install(app)
    app.add_middleware(errors.CatchAll)  # innermost of the three: a fault still gets its 500
    app.add_middleware(UploadLimit)
    app.add_middleware(Guard, hosts=hosts, token=token)
    app.openapi = _with_examples(app, session.read(lambda s: s.library.names[0]))
    _offline_docs(app)

    @app.get("/", include_in_schema=False)
    def index():
        return RedirectResponse("/web/index.html")

    if WEB_DIR.is_dir():
        app.mount("/web", StaticFiles(directory=WEB_DIR), name="web")
    return app
