"""A job's worker process: ``python -m studio.worker --state-dir DIR --job ID``.

It imports the job kind's function by its dotted path and runs it with a ``JobContext``; it writes its own
status: succeeded with the result, failed with the traceback, or, on SIGTERM, cancelled (when a cancel
was asked) or interrupted (the server is stopping; a resumable job continues from its checkpoint later).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
import traceback
from pathlib import Path

from studio.job_kinds import JOB_KINDS
from studio.jobs import JobStore
from studio.policy import resolve


class JobStopped(BaseException):
    """Raised in the job by SIGTERM; a BaseException so that job code's ``except Exception`` lets it pass."""


class JobContext:
    def __init__(self, store: JobStore, job: dict, upload_dir: Path | None):
        self.store = store
        self.job_id = job["id"]
        self.params = job["params"]
        self.resume = bool(job["resume"])
        self.job_dir = store.job_dir(self.job_id)
        self.upload_dir = upload_dir
        self._last_write = 0.0
        self._curve = open(self.job_dir / "progress.jsonl", "a")

    def log(self, message: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)

    def progress(self, fraction: float, message: str = "", force: bool = False, **metrics: float) -> None:
        """Report progress in [0, 1]; metrics (with a ``step``) go to the learning curve."""
        if metrics:
            self._curve.write(json.dumps({"time": time.time(), **metrics}) + "\n")
            self._curve.flush()
        now = time.time()
        if force or now - self._last_write > 0.2:  # the database sees at most five writes a second
            self.store.update(self.job_id, progress=float(min(max(fraction, 0.0), 1.0)), message=message)
            self._last_write = now

    def register_checkpoint(self, path: Path, kind: str) -> None:
        self.store.register_checkpoint(self.job_id, kind, str(Path(path).resolve()))
        self.log(f"registered {kind} checkpoint {path}")

    def clip_paths(self, names: list[str]) -> list[Path]:
        """Fetched clips by name, then uploaded ones."""
        from bfm.assets import require_assets

        folders = [require_assets().motion_dir] + ([self.upload_dir] if self.upload_dir else [])
        paths = []
        for name in names:
            hit = next((f / f"{name}.npz" for f in folders if (f / f"{name}.npz").is_file()), None)
            if hit is None:
                raise FileNotFoundError(f"no clip named '{name}' in {', '.join(map(str, folders))}")
            paths.append(hit)
        return paths


def _on_sigterm(signum, frame):
    raise JobStopped()


def run(state_dir: Path, job_id: str, upload_dir: Path | None) -> int:
    store = JobStore(state_dir)
    job = store.get(job_id)
    if job is None:
        print(f"worker: no job {job_id} in {store.path}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, _on_sigterm)
    store.update(job_id, status="running", pid=os.getpid(), attempts=job["attempts"] + 1,
                 message="resuming" if job["resume"] else "running")
    ctx = JobContext(store, job, upload_dir)
    ctx.log(f"job {job_id} ({job['kind']}) attempt {job['attempts'] + 1}"
            + (" resuming from its checkpoint" if job["resume"] else "") + f", params {json.dumps(job['params'])}")
    try:
        import torch

        torch.set_num_threads(1)
        fn = resolve(JOB_KINDS[job["kind"]].target)
        result = fn(ctx, **job["params"])
    except JobStopped:
        cancelled = bool((store.get(job_id) or {}).get("cancel_requested"))
        status = "cancelled" if cancelled else "interrupted"
        ctx.log(f"stopped: {status}")
        store.settle(job_id, status, message=status)
        return 0
    except Exception as exc:
        text = traceback.format_exc()
        print(text, flush=True)
        store.settle(job_id, "failed", message=f"{type(exc).__name__}: {exc}", error=text)
        return 1
    store.update(job_id, progress=1.0)
    store.settle(job_id, "succeeded", message="done", result=json.dumps(result or {}))
    ctx.log("done")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--state-dir", type=Path, required=True)
    parser.add_argument("--job", required=True)
    parser.add_argument("--upload-dir", type=Path, default=None)
    args = parser.parse_args(argv)
    return run(args.state_dir, args.job, args.upload_dir)


if __name__ == "__main__":
    raise SystemExit(main())
