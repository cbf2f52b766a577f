"""Who may act on the studio. A page on any site the user visits can send requests to a server on their
machine, so every request must name this server in its Host (a rebound DNS name does not) and, if it
says where it comes from, come from a page this server served (Origin). Off loopback, a state-changing
request also carries the studio's token: as ``Authorization: Bearer <token>``, or as the cookie set by
opening a page once with ``?token=<token>``."""

from __future__ import annotations

import hmac
import json
import os
import secrets
from http.cookies import SimpleCookie
from urllib.parse import parse_qs, urlencode

TOKEN_ENV = "BFM_STUDIO_TOKEN"
COOKIE = "bfm_studio_token"
LOOPBACK = ("127.0.0.1", "localhost", "::1")
SAFE_METHODS = ("GET", "HEAD", "OPTIONS")


def served_hosts(host: str, port: int) -> set[str] | None:
    """The Host values a request to this server may carry; None when bound to every address (any name
    can reach it, and the token guards it)."""
    if host in ("0.0.0.0", "::", ""):
        return None
    names = LOOPBACK if host in LOOPBACK else (host,)
    return {f"[{n}]:{port}" if ":" in n else f"{n}:{port}" for n in names}


def access_token(host: str) -> str | None:
    """The token state-changing requests need: from the environment if set, else a new one off loopback."""
    if os.environ.get(TOKEN_ENV):
        return os.environ[TOKEN_ENV]
    return None if host in LOOPBACK else secrets.token_urlsafe(24)


class Guard:
    """ASGI middleware refusing foreign Hosts and Origins (403) and, with a token, state-changing
    requests without it (401)."""

    def __init__(self, app, hosts: set[str] | None, token: str | None):
        self.app, self.hosts, self.token = app, hosts, token

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":  # the API serves no websockets
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        host = headers.get("host", "").lower()
        if self.hosts is not None and host not in self.hosts:
            return await _refuse(send, 403, "this server does not answer to that Host name")
        origin = headers.get("origin")
        if origin is not None and origin.lower() not in (f"http://{host}", f"https://{host}"):
            return await _refuse(send, 403, "cross-site requests are refused (the Origin is not this server)")
        if self.token is None:
            return await self.app(scope, receive, send)
        query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        if scope["method"] == "GET" and "token" in query:
            return await self._set_cookie(scope, send, query)
        if scope["method"] not in SAFE_METHODS and not self._authorised(headers):
            return await _refuse(send, 401, "this studio needs its token: 'Authorization: Bearer <token>' "
                                            "(printed at start), or open a page once with ?token=<token>")
        return await self.app(scope, receive, send)

    def _authorised(self, headers: dict[str, str]) -> bool:
        given = headers.get("authorization", "").removeprefix("Bearer ").strip()
        if not given:
            cookie = SimpleCookie(headers.get("cookie", ""))
            given = cookie[COOKIE].value if COOKIE in cookie else ""
        return hmac.compare_digest(given.encode(), self.token.encode())

    async def _set_cookie(self, scope, send, query: dict) -> None:
        if not hmac.compare_digest(query.pop("token")[0].encode(), self.token.encode()):
            return await _refuse(send, 401, "wrong token")
        rest = urlencode(query, doseq=True)
        location = scope["path"] + (f"?{rest}" if rest else "")
        cookie = f"{COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict"
        await send({"type": "http.response.start", "status": 303,
                    "headers": [(b"location", location.encode()), (b"set-cookie", cookie.encode()),
                                (b"content-length", b"0")]})
        await send({"type": "http.response.body", "body": b""})


async def _refuse(send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})
