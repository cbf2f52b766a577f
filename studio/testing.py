"""Run a real ``bfm-studio`` process for tests and benchmarks, and talk to its API."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

_REPO_ROOT = Path(__file__).resolve().parents[1]
TEST_CLIPS = ("walk_forward_loop_002__A022", "idle_turn_270_001__A048")


class StudioProcess:
    """``python -m studio.server`` in a subprocess; ``urls`` once it printed them; stopped on exit."""

    def __init__(self, state_dir: Path, *extra: str, clips=TEST_CLIPS, viewer: bool = False,
                 checkpoints: Path | None = None, startup_s: float = 90.0):
        self.state_dir = Path(state_dir)
        self.args = [sys.executable, "-m", "studio.server", "--port", "0", "--viser-port", "0",
                     "--state-dir", str(self.state_dir), *extra]
        if clips:
            self.args += ["--clips", ",".join(clips)]
        if not viewer:
            self.args.append("--no-viewer")
        if checkpoints is not None:
            self.args += ["--checkpoints", str(checkpoints)]
        self.startup_s = startup_s
        self.proc: subprocess.Popen | None = None
        self.urls: dict = {}
        self.output: list[str] = []

    def start(self) -> StudioProcess:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     cwd=_REPO_ROOT, env=env, start_new_session=True)
        ready = threading.Event()

        def read() -> None:
            for line in self.proc.stdout:
                self.output.append(line.rstrip())
                if line.startswith("STUDIO_URLS "):
                    self.urls = json.loads(line.split(" ", 1)[1])
                    ready.set()
            ready.set()

        threading.Thread(target=read, daemon=True).start()
        if not ready.wait(self.startup_s) or not self.urls:
            self.stop()
            raise RuntimeError("the studio did not start:\n" + "\n".join(self.output[-40:]))
        return self

    @property
    def api(self) -> str:
        return self.urls["api"].removesuffix("/api")

    def client(self, timeout: float = 30.0) -> httpx.Client:
        return httpx.Client(base_url=self.api, timeout=timeout)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 30.0) -> int | None:
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            return self.proc.wait(10)

    def __enter__(self) -> StudioProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def save_untrained_bfm(path: Path) -> Path:
    """An untrained BFM policy file of the real architecture: enough to exercise the latent paths and to
    build residual jobs on (it does not balance)."""
    from bfm.foundation.config import BFMTrainConfig
    from bfm.foundation.cvae import BFMCVAE
    from bfm.foundation.policy import BFMPolicy
    from bfm.robot import G1
    from bfm.sim import observations as obs
    from bfm.sim.env import EnvConfig

    cfg = BFMTrainConfig()
    nb, nj = len(G1.tracked_bodies), G1.num_joints
    privileged = obs.privileged_proprio_dim(nb, nj) + obs.privileged_goal_dim(nb, nj)
    model = BFMCVAE(EnvConfig().history_length * obs.real_proprio_frame_dim(nj), privileged, nj, cfg.cvae)
    BFMPolicy(model, cfg).save(path)
    return Path(path)


def wait_for(predicate, timeout: float = 60.0, interval: float = 0.2, what: str = "condition"):
    """Poll until ``predicate()`` returns something truthy; return it."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout} s waiting for {what}")
