"""Schemathesis against a real studio: every operation of the OpenAPI schema, every check, all four
phases (examples, coverage, fuzzing, stateful); no failure, no server error, and the server answering
afterwards. Jobs are queued but not run (``--workers 0``) so that generated training jobs cost nothing."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from studio.testing import StudioProcess

pytest.importorskip("schemathesis")
MAX_EXAMPLES = 25  # per operation and phase: about 2,200 requests, a few minutes on two busy cores
# A clip file's contents are beyond what a schema can say (it says "binary"): an unusable file is a 422
# there. Rollouts are real simulations, a second or more each: the coverage phase's hundred boundary
# combinations of them would take minutes; examples, fuzzing and stateful runs still reach them. A job's
# event stream runs until the job ends, and with no workers a queued job never does: schemathesis reads a
# stream to its end, so that operation is left to test_studio_api (a job followed to its end).
LEFT_OUT = 1  # operations the config disables
CONFIG = """
request-timeout = 120
[[operations]]
include-path = "/api/jobs/{job_id}/events"
enabled = false
[[operations]]
include-path = "/api/clips"
include-method = "POST"
checks.positive_data_acceptance.expected-statuses = ["2xx", "3xx", "401", "403", "404", "409", "422"]
[[operations]]
include-path = "/api/rollouts"
phases.coverage.enabled = false
"""


@pytest.mark.timeout(1800)  # 57 operations: about 15 minutes on two cores shared with a training run
def test_schemathesis_finds_nothing(tmp_path, assets):
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "schemathesis.toml").write_text(CONFIG)
    report, har = tmp_path / "report.json", tmp_path / "requests.har"
    with StudioProcess(tmp_path / "state", "--checkpoint", "none", "--workers", "0",
                       checkpoints=tmp_path / "checkpoints") as studio:
        run = subprocess.run(
            [str(Path(sys.executable).parent / "st"), "--config-file", str(tmp_path / "schemathesis.toml"), "run",
             f"{studio.api}/openapi.json", "--checks", "all", "--max-examples", str(MAX_EXAMPLES), "--seed", "7",
             "--workers", "1", "--no-color", "--report", "json,har", "--report-json-path", str(report),
             "--report-har-path", str(har)],
            capture_output=True, text=True, timeout=1500)
        with studio.client() as api:
            assert api.get("/api/health").status_code == 200
            assert api.get("/api/session/stats").json()["ticks"] > 0
    summary = json.loads(report.read_text())
    requests = len(json.loads(har.read_text())["log"]["entries"])
    print(f"schemathesis: {requests} requests, {summary['test_cases']}, {summary['running_time']:.0f} s")
    assert summary["failures"] == [] and summary["errors"] == [], run.stdout[-6000:]
    assert run.returncode == 0, run.stdout[-6000:]
    assert summary["operations"]["tested"] == summary["operations"]["total"] - LEFT_OUT >= 40
    assert requests >= 2000
