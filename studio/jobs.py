"""Background jobs: a persistent SQLite store and worker processes with a concurrency limit.

Each job runs in its own process (``python -m studio.worker``), in its own process group, with its log
in ``<state>/jobs/<id>/log.txt`` and its learning curve in ``progress.jsonl``. The worker writes its own
status and progress; this manager starts queued jobs, stops cancelled ones and settles those whose
worker died (killed, crashed) as failed with the tail of their log.

Restart rules: a clean server shutdown stops the workers and marks their jobs ``interrupted``; at start,
interrupted (or orphaned running) jobs of a resumable kind are queued again and resume from their own
checkpoint, the others stay interrupted. A worker still alive from a server that died hard is adopted.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

from studio.control_loop import background_priority
from studio.job_kinds import JOB_KINDS, JobKindError, validate_params

ACTIVE = ("queued", "running")
FINAL = ("succeeded", "failed", "cancelled", "interrupted")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, kind TEXT NOT NULL, params TEXT NOT NULL, status TEXT NOT NULL,
    created REAL NOT NULL, started REAL, finished REAL, progress REAL NOT NULL DEFAULT 0,
    message TEXT NOT NULL DEFAULT '', pid INTEGER, attempts INTEGER NOT NULL DEFAULT 0,
    resume INTEGER NOT NULL DEFAULT 0, cancel_requested INTEGER NOT NULL DEFAULT 0,
    result TEXT, error TEXT
);
CREATE TABLE IF NOT EXISTS checkpoints (
    job_id TEXT NOT NULL, kind TEXT NOT NULL, path TEXT NOT NULL, created REAL NOT NULL
);
"""


class JobError(ValueError):
    """A job request that cannot be done (unknown job, wrong state); nothing was changed."""


class JobStore:
    """Thread-safe access to the job database; workers open their own store on the same file."""

    def __init__(self, state_dir: Path):
        self.state_dir = Path(state_dir)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.state_dir / "jobs.sqlite"
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, timeout=30.0, check_same_thread=False, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.executescript(_SCHEMA)

    def job_dir(self, job_id: str) -> Path:
        return self.state_dir / "jobs" / job_id

    def execute(self, sql: str, args: tuple = ()) -> list[dict]:
        with self._lock:
            return [dict(r) for r in self._db.execute(sql, args).fetchall()]

    def insert(self, kind: str, params: dict) -> str:
        job_id = time.strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]
        self.execute("INSERT INTO jobs (id, kind, params, status, created, message) VALUES (?, ?, ?, 'queued', ?, ?)",
                     (job_id, kind, json.dumps(params), time.time(), "queued"))
        self.job_dir(job_id).mkdir(parents=True, exist_ok=True)
        return job_id

    def get(self, job_id: str) -> dict | None:
        rows = self.execute("SELECT * FROM jobs WHERE id = ?", (job_id,))
        return _decode(rows[0]) if rows else None

    def list(self, limit: int = 200) -> list[dict]:
        return [_decode(r) for r in self.execute("SELECT * FROM jobs ORDER BY created DESC LIMIT ?", (limit,))]

    def update(self, job_id: str, **fields) -> None:
        if "result" in fields and not isinstance(fields["result"], (str, type(None))):
            fields["result"] = json.dumps(fields["result"])
        cols = ", ".join(f"{k} = ?" for k in fields)
        self.execute(f"UPDATE jobs SET {cols} WHERE id = ?", (*fields.values(), job_id))

    def settle(self, job_id: str, status: str, **fields) -> bool:
        """Move a job that is still active to a final status; False if it already has one."""
        with self._lock:
            cur = self._db.execute(
                "UPDATE jobs SET status = ?, finished = ?, pid = NULL"
                + "".join(f", {k} = ?" for k in fields)
                + " WHERE id = ? AND status IN ('queued', 'running')",
                (status, time.time(), *fields.values(), job_id))
            return cur.rowcount == 1

    def register_checkpoint(self, job_id: str, kind: str, path: str) -> None:
        self.execute("INSERT INTO checkpoints (job_id, kind, path, created) VALUES (?, ?, ?, ?)",
                     (job_id, kind, str(path), time.time()))

    def checkpoints(self) -> list[dict]:
        return self.execute("SELECT * FROM checkpoints ORDER BY created")


def _decode(row: dict) -> dict:
    row["params"] = json.loads(row["params"])
    row["result"] = json.loads(row["result"]) if row["result"] else None
    row["resume"] = bool(row["resume"])
    row["cancel_requested"] = bool(row["cancel_requested"])
    return row


def _worker_alive(pid: int | None, job_id: str) -> bool:
    """Is ``pid`` a live worker process of this job (and not a recycled pid)?"""
    if not pid:
        return False
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    zombie = stat.rsplit(")", 1)[-1].split()[0] == "Z"
    return not zombie and b"studio.worker" in cmdline and job_id.encode() in cmdline


def _background() -> None:
    """In a worker before exec: training is best-effort work, behind the studio's control loop."""
    background_priority(10)


def log_tail(path: Path, lines: int = 40) -> str:
    if not path.exists():
        return ""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        f.seek(max(0, f.tell() - 64_000))
        text = f.read().decode("utf-8", "replace")
    return "\n".join(text.splitlines()[-lines:])


class JobManager:
    def __init__(self, state_dir: Path, max_workers: int = 1, upload_dir: Path | None = None,
                 poll_s: float = 0.25, stop_grace_s: float = 5.0):
        self.store = JobStore(state_dir)
        self.max_workers = max(0, int(max_workers))  # 0: jobs wait queued (API tests)
        self.upload_dir = upload_dir
        self.poll_s = poll_s
        self.stop_grace_s = stop_grace_s
        self._procs: dict[str, subprocess.Popen] = {}
        self._adopted: set[str] = set()
        self._kill_at: dict[str, float] = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.recover()

    # --- requests ---------------------------------------------------------------------------------
    def submit(self, kind: str, params: dict) -> dict:
        clean = validate_params(kind, params)  # raises JobKindError
        job_id = self.store.insert(kind, clean)
        self._schedule()
        return self.store.get(job_id)

    def get(self, job_id: str) -> dict:
        job = self.store.get(job_id)
        if job is None:
            raise KeyError(f"no job '{job_id}'")
        job["log_path"] = str(self.log_path(job_id))
        return job

    def list(self) -> list[dict]:
        return self.store.list()

    def log_path(self, job_id: str) -> Path:
        return self.store.job_dir(job_id) / "log.txt"

    def logs(self, job_id: str, lines: int = 200) -> str:
        self.get(job_id)
        return log_tail(self.log_path(job_id), lines)

    def curve(self, job_id: str) -> list[dict]:
        self.get(job_id)
        path = self.store.job_dir(job_id) / "progress.jsonl"
        if not path.exists():
            return []
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]

    def cancel(self, job_id: str) -> dict:
        with self._lock:
            job = self.get(job_id)
            if job["status"] not in ACTIVE:
                raise JobError(f"job {job_id} is already {job['status']}")
            self.store.update(job_id, cancel_requested=1)
            if job["status"] == "queued" and job_id not in self._procs:
                self.store.settle(job_id, "cancelled", message="cancelled before it started")
            else:
                self._signal(job_id, job["pid"], signal.SIGTERM)
                self._kill_at[job_id] = time.time() + self.stop_grace_s
        return self.get(job_id)

    def checkpoints(self) -> list[dict]:
        return self.store.checkpoints()

    def running_count(self) -> int:
        return len(self.store.execute("SELECT id FROM jobs WHERE status = 'running'"))

    # --- the monitor ------------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._monitor, name="job-monitor", daemon=True)
            self._thread.start()

    def shutdown(self, stop_workers: bool = True) -> None:
        """Stop the monitor; with ``stop_workers`` end every worker and mark its job interrupted."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if not stop_workers:
            return
        with self._lock:
            running = self.store.execute("SELECT id, pid FROM jobs WHERE status = 'running'")
            for row in running:
                self.store.update(row["id"], message="interrupted: the server stopped")
                self._signal(row["id"], row["pid"], signal.SIGTERM)
            deadline = time.time() + self.stop_grace_s
            for row in running:
                while _worker_alive(row["pid"], row["id"]) and time.time() < deadline:
                    self._reap(row["id"])
                    time.sleep(0.05)
                if _worker_alive(row["pid"], row["id"]):
                    self._signal(row["id"], row["pid"], signal.SIGKILL)
                self._reap(row["id"], wait=True)
                self.store.settle(row["id"], "interrupted", message="interrupted: the server stopped")

    def _monitor(self) -> None:
        while not self._stop.wait(self.poll_s):
            try:
                self._poll()
            except Exception as exc:  # the monitor must keep going
                print(f"job monitor: {type(exc).__name__}: {exc}", file=sys.stderr)

    def _poll(self) -> None:
        with self._lock:
            # A worker that wrote its own final status is no longer 'running' in the store: wait for it
            # here, or it stays a zombie until the server exits.
            codes = {job_id: self._reap(job_id) for job_id in list(self._procs)}
            for row in self.store.execute("SELECT id, pid, cancel_requested FROM jobs WHERE status = 'running'"):
                job_id = row["id"]
                rc = codes.get(job_id)
                alive = job_id in self._procs or _worker_alive(row["pid"], job_id)
                if alive:
                    if job_id in self._kill_at and time.time() > self._kill_at[job_id]:
                        self._signal(job_id, row["pid"], signal.SIGKILL)
                    continue
                self._settle_dead(job_id, rc, bool(row["cancel_requested"]))
            self._schedule()

    def _settle_dead(self, job_id: str, rc: int | None, cancel_requested: bool) -> None:
        """A worker that is gone while its job still says running: cancelled, or failed with its log."""
        self._kill_at.pop(job_id, None)
        self._adopted.discard(job_id)
        if cancel_requested:
            self.store.settle(job_id, "cancelled", message="cancelled")
            return
        how = "was killed by a signal" if rc is not None and rc < 0 else f"exited with code {rc}"
        if rc is None:
            how = "is gone"
        tail = log_tail(self.log_path(job_id))
        self.store.settle(job_id, "failed", message=f"the worker {how} without finishing",
                          error=f"worker {how}\n--- log tail ---\n{tail}")

    def _schedule(self) -> None:
        with self._lock:
            free = self.max_workers - self.running_count()
            if free <= 0 or self._stop.is_set():
                return
            queued = self.store.execute("SELECT id FROM jobs WHERE status = 'queued' AND cancel_requested = 0 "
                                        "ORDER BY created LIMIT ?", (free,))
            for row in queued:
                self._launch(row["id"])

    def _launch(self, job_id: str) -> None:
        job_dir = self.store.job_dir(job_id)
        job_dir.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "studio.worker", "--state-dir", str(self.store.state_dir), "--job", job_id]
        if self.upload_dir is not None:
            cmd += ["--upload-dir", str(self.upload_dir)]
        log = open(job_dir / "log.txt", "ab")
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
        # Status moves to running here, so the concurrency limit holds before the worker is up.
        self.store.update(job_id, status="running", started=time.time(), message="starting the worker")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env=env, cwd=os.getcwd(), preexec_fn=_background)
        log.close()
        self.store.update(job_id, pid=proc.pid)
        self._procs[job_id] = proc

    def _reap(self, job_id: str, wait: bool = False) -> int | None:
        proc = self._procs.get(job_id)
        if proc is None:
            return None
        rc = proc.wait(timeout=5.0) if wait else proc.poll()
        if rc is not None:
            del self._procs[job_id]
        return rc

    def _signal(self, job_id: str, pid: int | None, sig: int) -> None:
        if pid and (job_id in self._procs or _worker_alive(pid, job_id)):
            try:
                os.killpg(pid, sig)  # the worker leads its own process group
            except ProcessLookupError:
                pass

    # --- restart recovery -------------------------------------------------------------------------
    def recover(self) -> None:
        for job in self.store.list(limit=10_000):
            if job["status"] == "running" and _worker_alive(job["pid"], job["id"]):
                self._adopted.add(job["id"])
                self.store.update(job["id"], message="adopted after a server restart")
                continue
            orphan = job["status"] == "running"
            if not (orphan or job["status"] == "interrupted"):
                continue
            kind = JOB_KINDS.get(job["kind"])
            if kind is not None and kind.resumable and not job["cancel_requested"]:
                self.store.update(job["id"], status="queued", resume=1, pid=None, finished=None,
                                  message="queued again after a server restart; resumes from its checkpoint")
            elif orphan:
                self.store.settle(job["id"], "interrupted", message="interrupted: the server stopped")


__all__ = ["JobManager", "JobStore", "JobError", "JobKindError", "JOB_KINDS"]
