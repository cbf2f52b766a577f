"""Roll a policy over every clip of a library from its start and report the paper's metrics per clip.

A policy here is any callable ``policy(env) -> joint targets (N, 23)``, so the proxy agent, the BFM in
any control mode and the baselines are all measured by the same runner.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch

from bfm.metrics import METRIC_NAMES, MetricAccumulator, frame_errors
from bfm.motion.library import MotionLibrary
from bfm.sim.env import EnvConfig, TrackingEnv
from bfm.sim.randomization import RandomizationConfig

Policy = Callable[[TrackingEnv], torch.Tensor]


@dataclasses.dataclass
class ClipResult:
    clip: str
    success: float  # share of repeats tracked to the clip's end without termination
    steps: float  # mean control steps survived
    metrics: dict[str, float]
    tracked: float = 0.0  # mean share of the clip's steps followed before failing (1 when tracked to its end)


@dataclasses.dataclass
class EvalResult:
    clips: list[ClipResult]

    @property
    def success_rate(self) -> float:
        return sum(c.success for c in self.clips) / max(len(self.clips), 1)

    def mean(self, metric: str) -> float:
        return sum(c.metrics[metric] for c in self.clips) / max(len(self.clips), 1)

    @property
    def tracked_share(self) -> float:
        """Mean over clips of the share of steps followed: tells policies apart while none tracks whole clips
        (MPKPE alone favours one that fails early, before its error grows)."""
        return sum(c.tracked for c in self.clips) / max(len(self.clips), 1)

    def worst_of(self, other: EvalResult) -> EvalResult:
        """Per clip, the lower success and tracked share of the two evaluations (of the same clips), with
        this one's metrics: a clip counts as tracked only where it is tracked in both."""
        by_name = {c.clip: c for c in other.clips}
        if set(by_name) != {c.clip for c in self.clips}:
            raise ValueError("worst_of needs two evaluations of the same clips")
        return EvalResult([dataclasses.replace(c, success=min(c.success, by_name[c.clip].success),
                                               tracked=min(c.tracked, by_name[c.clip].tracked))
                           for c in self.clips])

    def subset(self, names: set[str]) -> EvalResult:
        return EvalResult([c for c in self.clips if c.clip in names])

    def table(self, title: str = "") -> str:
        head = f"{'clip':40s} {'success':>7s} {'steps':>6s} " + " ".join(f"{m:>9s}" for m in METRIC_NAMES)
        rows = [title, head] if title else [head]
        for c in self.clips:
            rows.append(f"{c.clip:40s} {c.success:7.2f} {c.steps:6.0f} "
                        + " ".join(f"{c.metrics[m]:9.4f}" for m in METRIC_NAMES))
        rows.append(f"{'overall':40s} {self.success_rate:7.2f} {'':6s} "
                    + " ".join(f"{self.mean(m):9.4f}" for m in METRIC_NAMES))
        return "\n".join(rows)

    def to_dict(self) -> dict:
        return {"success_rate": self.success_rate, "mean": {m: self.mean(m) for m in METRIC_NAMES},
                "clips": [dataclasses.asdict(c) for c in self.clips]}


# A clip counts as tracked when the mean link distance never exceeds this (PHC's success criterion); the
# evaluation env terminates there, with no termination curriculum.
SUCCESS_DISTANCE = 0.5
# A velocity command does not ask the robot to be where the clip's root is, so locomotion is not judged by
# the distance to the reference: it fails when it falls, i.e. its root drops below this share of the
# reference root's height.
FALL_HEIGHT_FRACTION = 0.6


def fallen(result) -> torch.Tensor:
    return result.robot.root_pos[:, 2] < FALL_HEIGHT_FRACTION * result.ref.root_pos[:, 2]


# The parts of Table II's randomisation an evaluation can leave out, to see which of them costs the clips.
RANDOMIZATION_PARTS = ("dynamics", "torque", "pushes")


def steps_to_end(durations: torch.Tensor, dt: float) -> torch.Tensor:
    """Control steps from t=0 to each clip's end (at least one). Counted, not read off the float32 clock:
    344 steps of 0.02 s sum to 6.879994 s, short of a 6.88 s clip, so the longest clip of a set could never
    count as tracked (seen on a two-clip probe)."""
    return torch.ceil((durations - 1e-6) / dt).clamp_min(1)


def make_eval_env(library: MotionLibrary, env_config: EnvConfig, randomize: bool, repeats: int = 1,
                  seed: int = 1234, success_distance: float = SUCCESS_DISTANCE,
                  without: tuple[str, ...] = ()) -> TrackingEnv:
    """The evaluation protocol's env: one world per clip and repeat, no resets, no termination curriculum.

    ``without`` names parts of the randomisation (RANDOMIZATION_PARTS) left out when ``randomize`` is on."""
    unknown = sorted(set(without) - set(RANDOMIZATION_PARTS))
    if unknown:
        raise ValueError(f"unknown randomisation part(s) {unknown}; choose from {list(RANDOMIZATION_PARTS)}")
    randomization = env_config.randomization.for_evaluation() if randomize else RandomizationConfig.off()
    if randomize and not randomization.enabled:
        randomization = RandomizationConfig()
    if randomize and without:
        randomization = dataclasses.replace(randomization, **{f"randomize_{part}": False for part in without})
    cfg = dataclasses.replace(
        env_config, num_envs=library.num_clips * repeats, randomization=randomization, seed=seed,
        max_episode_s=1.0e9, termination_distance=success_distance,
        termination_curriculum=dataclasses.replace(env_config.termination_curriculum, enabled=False),
    )
    return TrackingEnv(cfg, library)


@torch.no_grad()
def evaluate(policy: Policy, env: TrackingEnv, repeats: int = 1, max_seconds: float | None = None,
             on_step: Callable[[TrackingEnv, object], None] | None = None,
             failure: Callable[[object], torch.Tensor] | None = None) -> EvalResult:
    """Every clip from t=0 (``repeats`` worlds each) until its end or termination; no resets.

    ``failure(result) -> (N,) bool`` replaces the env's termination as what ends a world (e.g. ``fallen``
    for locomotion, with an env built with ``success_distance=inf``)."""
    lib = env.library
    n = lib.num_clips * repeats
    if env.num_envs != n:
        raise ValueError(f"the eval env must have {n} worlds (clips x repeats), has {env.num_envs}")
    clip_ids = torch.arange(lib.num_clips).repeat(repeats)
    env.reset_to(torch.arange(n), clip_ids, torch.zeros(n))
    alive = torch.ones(n, dtype=torch.bool)
    success = torch.zeros(n, dtype=torch.bool)
    steps = torch.zeros(n)
    acc = MetricAccumulator(n)
    durations = lib.duration[clip_ids]
    if max_seconds is not None:
        durations = durations.clamp(max=max_seconds)
    needed = steps_to_end(durations, env.dt)
    horizon = int(needed.max().item())
    for _ in range(horizon):
        targets = policy(env)
        result = env.step_targets(targets, auto_reset=False)
        if on_step is not None:
            on_step(env, result)
        acc.add(frame_errors(result.robot, result.ref), alive)
        steps += alive.float()
        reached_end = steps >= needed
        failed = result.terminated if failure is None else failure(result) | result.unstable
        success |= alive & reached_end & ~failed
        alive &= ~failed & ~reached_end
        if not alive.any():
            break
    means = acc.means()
    tracked = (steps / needed).clamp(max=1.0)
    clips = []
    for c, name in enumerate(lib.names):
        idx = clip_ids == c
        clips.append(ClipResult(
            clip=name, success=float(success[idx].float().mean()), steps=float(steps[idx].mean()),
            metrics={m: float(means[m][idx].mean()) for m in METRIC_NAMES}, tracked=float(tracked[idx].mean()),
        ))
    return EvalResult(clips)
