"""How refusals and faults are answered: typed errors to their 4xx, validation problems by field (never
echoing the input), 405 with the methods the path really has, and any other exception as a logged 500
with an error id, so a fault never drops the connection."""

from __future__ import annotations

import logging
import re
import uuid

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import TypeAdapter
from starlette.exceptions import HTTPException as StarletteHTTPException

from bfm.interface import MaskError
from bfm.motion.clip import ClipError
from studio.job_kinds import JobKindError
from studio.jobs import JobError
from studio.policy import CheckpointError
from studio.recording import RecordingError
from studio.routes.common import NotFoundError
from studio.routes.residuals import NotLearned
from studio.session import ConflictError, SessionError
from studio.uploads import LibraryFull, UploadBusy

log = logging.getLogger("studio.api")
STATUS = ((NotFoundError, 404), (KeyError, 404), (MaskError, 422), (JobKindError, 422), (ClipError, 422),
          (NotLearned, 422), (CheckpointError, 409), (ConflictError, 409), (JobError, 409), (LibraryFull, 409),
          (RecordingError, 409), (UploadBusy, 429), (SessionError, 400))
_UNION_TAGS = {"MaskByNames", "MaskByBits", "imitation", "proxy", "tsne", "residual"}  # members named in locs
_ABSOLUTE_PATH = re.compile(r"(?<![\w.])/(?:[^\s/'\"]+/)+([^\s/'\"]+)")


def public(message: str, limit: int = 400) -> str:
    """A message fit to send: server paths reduced to their file names, bounded in length."""
    return _ABSOLUTE_PATH.sub(lambda m: m.group(1) if not m.group(0).startswith("/api/") else m.group(0),
                              message)[:limit]


def _problem(status: int, detail: str, headers: dict | None = None, **extra) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": public(detail), **extra}, headers=headers)


def _typed(status: int):
    async def handler(request: Request, exc: Exception):
        return _problem(status, exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc))
    return handler


def _range(schema: dict, defs: dict, loc: list) -> str:
    """The documented range of the field at ``loc`` in a JSON schema, as words ('' if none)."""
    def deref(node: dict) -> dict:
        while "$ref" in node:
            node = defs.get(node["$ref"].rsplit("/", 1)[-1], {})
        return node

    for key in loc:
        schema = deref(schema)
        options = [deref(o) for o in schema.get("anyOf") or schema.get("oneOf") or [schema]]
        if isinstance(key, int):
            nxt = [o["prefixItems"][key] if key < len(o.get("prefixItems", [])) else o.get("items") for o in options]
        else:
            nxt = [o.get("properties", {}).get(key) for o in options]
        nxt = [n for n in nxt if n]
        if not nxt:
            return ""
        schema = nxt[0]
    schema = next((o for o in schema.get("anyOf", [schema]) if o.get("type") != "null"), schema)
    low = schema.get("minimum", schema.get("exclusiveMinimum"))
    high = schema.get("maximum", schema.get("exclusiveMaximum"))
    if low is None and high is None:
        return ""
    kind = schema.get("type", "value")
    article = "an" if kind[0] in "aeiou" else "a"
    return f" ({article} {kind} from {'-∞' if low is None else low} to {'∞' if high is None else high})"


def _bounds(request: Request, loc: list) -> str:
    route = request.scope.get("route")
    body = getattr(route, "body_field", None)
    if not loc or loc[0] != "body" or body is None:
        return ""
    try:
        schema = TypeAdapter(body.field_info.annotation).json_schema()
    except Exception:  # a field without a JSON schema (an upload): no range to name
        return ""
    return _range(schema, schema.get("$defs", {}), [k for k in loc[1:] if k not in _UNION_TAGS])


async def _invalid(request: Request, exc: RequestValidationError):
    errors = [{"loc": list(e["loc"]), "msg": e["msg"] + ("" if e["type"].endswith(("_than", "_equal"))
                                                          else _bounds(request, list(e["loc"])))}
              for e in exc.errors()[:20]]
    detail = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in errors) or "invalid request"
    return _problem(422, detail, errors=errors)


def _allowed_methods(app: FastAPI, path: str) -> list[str]:
    """The methods the schema gives this path (routers nest, so the router's own 405 names only one
    route's methods)."""
    methods = set()
    for template, operations in app.openapi()["paths"].items():
        if re.fullmatch(re.sub(r"\\{[^/]+?\\}", "[^/]+", re.escape(template)), path):
            methods |= {m.upper() for m in operations}
    if "GET" in methods:
        methods.add("HEAD")
    return sorted(methods) or ["GET", "HEAD"]  # a static file


def install(app: FastAPI) -> None:
    for exc_type, status in STATUS:
        app.add_exception_handler(exc_type, _typed(status))
    app.add_exception_handler(RequestValidationError, _invalid)

    async def http_error(request: Request, exc: StarletteHTTPException):
        if exc.status_code == 405:
            return _problem(405, "method not allowed", {"Allow": ", ".join(_allowed_methods(app, request.url.path))})
        return _problem(exc.status_code, str(exc.detail), exc.headers)

    app.add_exception_handler(StarletteHTTPException, http_error)


class CatchAll:
    """ASGI middleware: an exception no handler took becomes a 500 naming an error id, logged with its
    traceback under that id; a stream that already started is closed cleanly."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def tracked(message):
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, tracked)
        except Exception as exc:
            error_id = uuid.uuid4().hex[:12]
            log.error("error %s on %s %s", error_id, scope.get("method"), scope.get("path"), exc_info=exc)
            if started:
                await send({"type": "http.response.body", "body": b"", "more_body": False})
                return
            response = _problem(500, f"internal error {error_id}: {type(exc).__name__}; the server logged it "
                                     "and keeps running", error_id=error_id)
            await response(scope, receive, send)
