"""``bfm-studio``: one process hosting the G1 session at 50 Hz, the viser 3D view and the REST API.

Threads: the session's control loop, viser's server (its own websocket port), uvicorn (the API port)
and the job monitor; training runs in worker processes. Binds to 127.0.0.1 unless told otherwise and
prints the URLs it actually got (a taken port moves on to the next free one).
"""

from __future__ import annotations

import dataclasses
import json
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import tyro

_REPO_ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class ServerConfig:
    """Where the studio serves, what it loads first and how it runs."""

    host: str = "127.0.0.1"  # address to bind (0.0.0.0 to serve other machines)
    port: int = 8000  # REST API and web pages (next free one if taken)
    viser_port: int = 8080  # viser 3D view (next free one if taken)
    state_dir: Path = _REPO_ROOT / "runs" / "studio"  # job store, job folders, uploaded clips, recordings, evaluations
    checkpoints: Path = _REPO_ROOT / "checkpoints"  # folder with <kind>/*.pt checkpoints
    # 'auto' (the last one loaded, else the BFM, else a proxy), 'none', or an id of GET /api/checkpoints
    checkpoint: str = "auto"
    clips: str | None = None  # comma-separated clip names (default: every fetched clip)
    clip: str | None = None  # clip to start on
    on_fall: str = "clip"  # after a fall: 'clip' (reset onto it), 'stand' (stand up where it is) or 'pause'
    workers: int = 1  # jobs running at once (0: queue jobs, run none)
    no_viewer: bool = False  # API only, no viser (headless use and tests)
    paused: bool = False  # start with the loop paused
    mesh_faces: int = 1500  # triangles per G1 body in the 3D view (fewer draw faster in software WebGL)
    no_realtime: bool = False  # do not ask for real-time scheduling of the control loop (it then runs at nice -10)
    lite_render: bool = False  # no environment lighting and no shadows: for browsers without a GPU


def parse_args(argv: list[str] | None) -> ServerConfig:
    return tyro.cli(ServerConfig, args=argv, prog="bfm-studio", description=__doc__)


def bind_socket(host: str, port: int, tries: int = 50) -> socket.socket:
    """A listening socket on ``port`` or the next free one (0: any free port)."""
    last: OSError | None = None
    for candidate in ([0] if port == 0 else range(port, port + tries)):
        sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, candidate))
            sock.listen(128)
            return sock
        except OSError as exc:
            sock.close()
            last = exc
    raise OSError(f"no free port from {port} to {port + tries - 1} on {host}: {last}")


def _free_port(host: str, start: int) -> int:
    sock = bind_socket(host, start)
    port = sock.getsockname()[1]
    sock.close()
    return port


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import torch
    import uvicorn

    from bfm.assets import AssetError, require_assets
    from studio.api import create_app
    from studio.control_loop import prioritise_the_server
    from studio.jobs import JobManager
    from studio.policy import NO_CHECKPOINT, CheckpointError, preferred, recalled, scan_checkpoints
    from studio.recording import RecordingStore
    from studio.routes.guard import access_token, served_hosts
    from studio.session import Session, SessionConfig, SessionError

    torch.set_num_threads(1)  # the loop's tensors are tiny; threads would only fight the physics
    sys.setswitchinterval(0.001)  # the control loop waits at most ~1 ms for the GIL, not the default 5
    prioritise_the_server()
    try:
        require_assets()
    except AssetError as exc:
        print(f"bfm-studio: {exc}", file=sys.stderr)
        return 1
    state_dir = args.state_dir.resolve()
    upload_dir = state_dir / "clips"
    clips = tuple(c for c in args.clips.split(",") if c) if args.clips else None
    try:
        session = Session(SessionConfig(clips=clips, clip=args.clip, upload_dir=upload_dir, state_dir=state_dir,
                                        on_fall=args.on_fall, realtime=not args.no_realtime))
    except (SessionError, KeyError) as exc:
        print(f"bfm-studio: {exc}", file=sys.stderr)
        return 1
    session.set_paused(args.paused)
    jobs = JobManager(state_dir, max_workers=args.workers, upload_dir=upload_dir)

    entries = scan_checkpoints(args.checkpoints, jobs.checkpoints())
    if args.checkpoint == "none":
        choice = None
    elif args.checkpoint == "auto":
        choice = preferred(entries, (recalled(state_dir) or {}).get("path"))
    else:
        choice = next((e for e in entries if e.id == args.checkpoint), None)
    if args.checkpoint not in ("auto", "none") and choice is None:
        print(f"bfm-studio: no checkpoint '{args.checkpoint}'; found {[e.id for e in entries]}", file=sys.stderr)
        return 1
    fallback = preferred(entries) if args.checkpoint == "auto" else None  # when the remembered one fails
    for candidate in dict.fromkeys(c for c in (choice, fallback) if c is not None):
        try:
            session.load_checkpoint(candidate.kind, candidate.path)
            break
        except CheckpointError as exc:
            print(f"bfm-studio: {exc}", file=sys.stderr)
    else:
        if choice is not None:
            print(f"bfm-studio: running with {NO_CHECKPOINT}", file=sys.stderr)

    api_sock = bind_socket(args.host, args.port)
    api_port = api_sock.getsockname()[1]
    host_for_urls = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
    urls = {"api": f"http://{host_for_urls}:{api_port}/api", "docs": f"http://{host_for_urls}:{api_port}/docs",
            "pages": f"http://{host_for_urls}:{api_port}/"}

    view = viser_server = None
    recordings = RecordingStore(state_dir / "recordings")
    if not args.no_viewer:
        import viser

        from studio.view import StudioView

        viser_server = viser.ViserServer(host=args.host, port=_free_port(args.host, args.viser_port) if args.viser_port
                                         else _free_port(args.host, 0), verbose=False)
        urls["viewer"] = f"http://{host_for_urls}:{viser_server.get_port()}"
        view = StudioView(viser_server, session, jobs, args.checkpoints.resolve(), args.mesh_faces, args.lite_render,
                          recordings)

    token = access_token(args.host)
    app = create_app(session, jobs, args.checkpoints.resolve(), upload_dir,
                     [state_dir / "evaluations", _REPO_ROOT / "runs" / "eval"], urls,
                     hosts=served_hosts(args.host, api_port), token=token, recordings=recordings)
    api = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off"))
    api_thread = threading.Thread(target=api.run, kwargs={"sockets": [api_sock]}, name="api", daemon=True)
    api_thread.start()
    jobs.start()
    session.start()
    if view is not None:
        view.start()
    while not api.started and api_thread.is_alive():
        time.sleep(0.05)

    policy = session.snapshot()["policy"]["label"]
    print("BFM Studio is running", flush=True)
    if "viewer" in urls:
        print(f"  3D studio (viser):  {urls['viewer']}")
    print(f"  web pages:          {urls['pages']}")
    print(f"  REST API:           {urls['api']}   (OpenAPI docs: {urls['docs']})")
    print(f"  model:              {policy}")
    print(f"  control loop:       {session.config.rate_hz:.0f} Hz, scheduling {session.scheduling}")
    print(f"  job store:          {jobs.store.path}")
    if token is not None:
        print(f"  access token:       {token}   (changes need 'Authorization: Bearer <token>'; "
              f"or open {urls['pages']}?token=<token> once)")
    if "viewer" in urls and args.host not in ("127.0.0.1", "localhost", "::1"):
        print("  warning: the 3D view has no authentication: whoever reaches its port can watch and steer "
              "the robot", file=sys.stderr)
    print("STUDIO_URLS " + json.dumps(urls), flush=True)

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5):
        if not api_thread.is_alive():
            print("bfm-studio: the API server stopped", file=sys.stderr)
            break
    print("bfm-studio: shutting down", flush=True)
    if view is not None:
        view.stop()
    session.stop()
    app.state.studio.uploads.close()
    jobs.shutdown(stop_workers=True)
    api.should_exit = True
    api_thread.join(timeout=5.0)
    if viser_server is not None:
        viser_server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
