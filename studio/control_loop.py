"""The session's control loop: a thread calling one tick at a fixed rate, and the timers that say how well
it keeps it.

The loop runs at an absolute deadline (no catch-up bursts after a late tick), asks for real-time
scheduling where allowed, and records each tick's wall and CPU time, the period between ticks, overruns,
and how long a change waited until a decision used it (``changed`` when a command changes state,
``applied`` when a tick's decision takes it).
"""

from __future__ import annotations

import collections
import os
import threading
import time
from collections.abc import Callable

import numpy as np


def prioritise_this_thread(realtime: bool) -> str:
    """Put the control loop ahead of other work on a busy 2-core machine (training runs, a browser
    rendering in software): real-time FIFO scheduling where allowed (Linux throttles real-time threads,
    and the loop sleeps most of each period), else nice -10, else nothing."""
    tid = threading.get_native_id()
    if realtime:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(10))
            return "SCHED_FIFO 10"
        except (OSError, AttributeError):
            pass
    try:
        os.setpriority(os.PRIO_PROCESS, tid, -10)
        return "nice -10"
    except (OSError, AttributeError):
        return "normal"


def prioritise_the_server() -> str:
    """For the server's other threads (the 3D view, the API), set before they start and inherited by them:
    nice -5, so that a thread holding the GIL or the session lock is rarely preempted by a browser or a
    training run while the loop waits behind it. Not real-time: these threads serve requests from outside,
    and at a real-time priority a busy one would starve the browser on the same machine (a drive-page
    recording meant to last 10 s took 15 with them at FIFO). Without the right to do so, normal priority."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, -5)
        return "nice -5"
    except (OSError, AttributeError):
        return "normal"


def background_priority(nice: int = 10) -> None:
    """In a child process (a training job, the upload worker): ``nice``, behind the studio."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except (OSError, AttributeError):
        pass


def _percentile(a: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(a, q)), 3) if len(a) else None


class LoopTimers:
    """Tick times, periods, overruns and change-to-action latencies (the last few thousand of each)."""

    def __init__(self):
        self.tick_ms: collections.deque = collections.deque(maxlen=5000)
        self.tick_cpu_ms: collections.deque = collections.deque(maxlen=5000)  # CPU time of the loop thread
        self.period_ms: collections.deque = collections.deque(maxlen=5000)
        self.latency: collections.deque = collections.deque(maxlen=1000)  # (ms, ticks) change -> action
        self.overruns = 0
        self._pending: list[tuple[int, float, int]] = []  # (version, time, tick) of unapplied changes

    def changed(self, version: int, tick: int) -> None:
        """A command made state ``version`` at ``tick``."""
        self._pending = self._pending[-999:] + [(version, time.perf_counter(), tick)]

    def applied(self, version: int, at: float, tick: int) -> None:
        """A decision at ``at`` (perf_counter) in ``tick`` used every change up to ``version``."""
        for v, t_change, tick_change in self._pending:
            if v <= version:
                self.latency.append(((at - t_change) * 1000.0, tick - tick_change))
        self._pending = [p for p in self._pending if p[0] > version]

    def forget_changes(self) -> None:
        """Changes made before the loop runs have no "next tick" to measure."""
        self._pending.clear()

    def ticked(self, start: float, cpu_start: float) -> None:
        self.tick_ms.append((time.perf_counter() - start) * 1000.0)
        self.tick_cpu_ms.append((time.thread_time() - cpu_start) * 1000.0)

    def summary(self) -> dict:
        tick, period, cpu = np.array(self.tick_ms), np.array(self.period_ms), np.array(self.tick_cpu_ms)
        lat = np.array(self.latency).reshape(-1, 2)
        pct = _percentile
        return {
            "overruns": self.overruns,
            "tick_ms": {"p50": pct(tick, 50), "p99": pct(tick, 99), "max": pct(tick, 100), "n": len(tick)},
            "tick_cpu_ms": {"p50": pct(cpu, 50), "p99": pct(cpu, 99), "max": pct(cpu, 100)},
            "period_ms": {"p50": pct(period, 50), "p99": pct(period, 99), "n": len(period)},
            "change_to_action_ms": {"p50": pct(lat[:, 0], 50), "p99": pct(lat[:, 0], 99), "n": len(lat)},
            "change_to_action_ticks": {"max": int(lat[:, 1].max()) if len(lat) else None,
                                       "p50": pct(lat[:, 1], 50)},
        }

    def clear(self) -> None:
        self.tick_ms.clear()
        self.tick_cpu_ms.clear()
        self.period_ms.clear()
        self.latency.clear()
        self.overruns = 0


class ControlLoop:
    """A thread calling ``tick`` at ``rate_hz`` until stopped."""

    def __init__(self, tick: Callable[[], None], rate_hz: float, realtime: bool, timers: LoopTimers):
        self.tick, self.rate_hz, self.realtime, self.timers = tick, rate_hz, realtime, timers
        self.scheduling = "not started"
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def running(self) -> bool:
        return self._thread is not None

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="studio-loop", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def _run(self) -> None:
        self.scheduling = prioritise_this_thread(self.realtime)
        period = 1.0 / self.rate_hz
        deadline = last = time.perf_counter()
        while not self._stop.is_set():
            now = time.perf_counter()
            self.timers.period_ms.append((now - last) * 1000.0)
            last = now
            self.tick()
            deadline += period
            delay = deadline - time.perf_counter()
            if delay > 0:
                self._stop.wait(delay)
            else:
                self.timers.overruns += 1
                deadline = time.perf_counter()  # never try to catch up with a burst of ticks
