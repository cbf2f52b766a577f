"""Velocity commands followed from a standing start: the studio's locomotion mode, measured.

Every command drives its own worlds of one batched env, all for the same time: the BFM in locomotion mode
with the goal of ``bfm.goals.velocity_goal``, the reference a clip of standing still. A world that falls
(``bfm.evaluation.fallen``) or goes unstable is counted and reset to standing at the origin, and goes on,
so falls are a rate per world-minute. Speed and yaw-rate errors (``bfm.metrics.command_errors``) are
averaged over the frames the robot is upright, and so is the velocity it went at, from 3 s after each start.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from bfm.evaluation import fallen, make_eval_env
from bfm.goals import velocity_goal
from bfm.metrics import command_errors, planar_velocity
from bfm.motion.clip import standing_clip
from bfm.motion.library import MotionLibrary
from bfm.sim.env import EnvConfig

SETTLE_S = 3.0  # the mean velocity leaves out the first seconds after a (re)start: the robot is starting off

# name: (vx m/s, vy m/s, yaw rate rad/s), in the heading frame (x forward, y left)
COMMANDS: dict[str, tuple[float, float, float]] = {
    "stand still": (0.0, 0.0, 0.0),
    "forward 0.5": (0.5, 0.0, 0.0),
    "forward 1.0": (1.0, 0.0, 0.0),
    "backward 0.3": (-0.3, 0.0, 0.0),
    "left 0.3": (0.0, 0.3, 0.0),
    "right 0.3": (0.0, -0.3, 0.0),
    "turn left 0.5": (0.0, 0.0, 0.5),
    "turn right 0.5": (0.0, 0.0, -0.5),
    "forward 0.5 turning 0.3": (0.5, 0.0, 0.3),
}


@dataclasses.dataclass
class CommandResult:
    name: str
    command: tuple[float, float, float]
    falls: int
    world_minutes: float
    speed_error: float  # mean |v_xy - command| over upright frames, m/s
    yaw_error: float  # mean |yaw rate - command| over upright frames, rad/s
    # mean (vx, vy, yaw rate) over the upright frames from settle_s after each (re)start: the gait's own
    # swing averages out, so this says whether the robot goes too fast, too slow or the wrong way
    velocity: tuple[float, float, float] = (float("nan"),) * 3
    upright_frames: float = 0.0  # world-frames upright: what pooling weighs the errors by

    @property
    def falls_per_minute(self) -> float:
        return self.falls / self.world_minutes

    def rates(self) -> dict[str, float]:
        return {"falls": self.falls, "world_minutes": self.world_minutes, "falls_per_min": self.falls_per_minute,
                "speed_err": self.speed_error, "yaw_err": self.yaw_error,
                # null where there is no one velocity (all commands together, or never upright): strict JSON
                "velocity": [v if math.isfinite(v) else None for v in self.velocity]}


def pooled(name: str, results: list[CommandResult]) -> CommandResult:
    """Several commands' results as one: falls over all world-minutes, errors over all upright frames."""
    frames = sum(r.upright_frames for r in results)
    total = max(frames, 1.0)
    speed = sum(r.speed_error * r.upright_frames for r in results) / total
    yaw = sum(r.yaw_error * r.upright_frames for r in results) / total
    return CommandResult(name, (float("nan"),) * 3, sum(r.falls for r in results),  # no one velocity for all
                         sum(r.world_minutes for r in results), speed, yaw, upright_frames=frames)


@torch.no_grad()
def follow_commands(policy, env_config: EnvConfig, worlds: int = 4, seconds: float = 20.0, randomize: bool = False,
                    seed: int = 1234, commands: dict[str, tuple[float, float, float]] = COMMANDS,
                    settle_s: float = SETTLE_S) -> tuple[list[CommandResult], CommandResult]:
    """Each command's result, and all commands pooled. ``policy`` is a BFM policy (``act(env, goal)``),
    put into locomotion mode here."""
    if worlds < 1 or seconds <= 0:
        raise ValueError("worlds must be at least 1 and seconds positive")
    policy = policy.with_mode("locomotion")
    library = MotionLibrary([standing_clip(seconds + 1.0)])
    n = len(commands) * worlds
    env = make_eval_env(library, env_config, randomize=randomize, repeats=n, seed=seed,
                        success_distance=float("inf"))
    command = torch.tensor(list(commands.values()), dtype=torch.float32).repeat_interleave(worlds, 0)
    goal = torch.cat([velocity_goal(worlds, *c)[0] for c in commands.values()])
    falls = torch.zeros(n, dtype=torch.long)
    upright = torch.zeros(n, dtype=torch.float64)
    sums = {"speed": torch.zeros(n, dtype=torch.float64), "yaw_rate": torch.zeros(n, dtype=torch.float64)}
    standing = torch.zeros(n, dtype=torch.long)
    since_start = torch.zeros(n)
    settled = torch.zeros(n, dtype=torch.float64)
    velocity = torch.zeros(n, 3, dtype=torch.float64)
    env.reset_to(torch.arange(n), standing, torch.zeros(n))
    try:
        for _ in range(int(round(seconds / env.dt))):
            result = env.step_targets(policy.act(env, goal), auto_reset=False, with_reward=False)
            since_start += env.dt
            down = fallen(result) | result.unstable
            weight = (~down).double()
            for key, error in command_errors(result.robot, command).items():
                sums[key] += torch.nan_to_num(error.double(), nan=0.0) * weight
            upright += weight
            steady = weight * (since_start > settle_s).double()
            now = torch.cat((planar_velocity(result.robot.root_quat, result.robot.root_lin_vel),
                             result.robot.root_ang_vel[:, 2:3]), -1)
            velocity += torch.nan_to_num(now.double(), nan=0.0) * steady[:, None]
            settled += steady
            falls += down.long()
            if down.any():
                idx = torch.nonzero(down).squeeze(-1)
                env.reset_to(idx, standing[idx], torch.zeros(len(idx)))
                since_start[idx] = 0.0
    finally:
        env.close()
    results = []
    for k, (name, values) in enumerate(commands.items()):
        part = slice(k * worlds, (k + 1) * worlds)
        count = float(upright[part].sum())
        steady = float(settled[part].sum())
        mean = velocity[part].sum(0) / steady if steady > 0 else torch.full((3,), float("nan"))
        results.append(CommandResult(name, values, int(falls[part].sum()), worlds * seconds / 60.0,
                                     float(sums["speed"][part].sum()) / max(count, 1.0),
                                     float(sums["yaw_rate"][part].sum()) / max(count, 1.0),
                                     tuple(float(v) for v in mean), upright_frames=count))
    return results, pooled("commands", results)


def table(results: list[CommandResult], overall: CommandResult, title: str = "") -> str:
    head = (f"{'command':26s} {'vx':>5s} {'vy':>5s} {'yaw':>5s} {'falls/min':>9s} {'speed_err':>9s} {'yaw_err':>8s}"
            f"   {'went vx':>7s} {'vy':>5s} {'yaw':>5s}")
    rows = [title, head] if title else [head]
    for r in results:
        vx, vy, yaw = r.command
        gx, gy, gyaw = r.velocity
        rows.append(f"{r.name:26s} {vx:5.2f} {vy:5.2f} {yaw:5.2f} {r.falls_per_minute:9.2f} {r.speed_error:9.3f} "
                    f"{r.yaw_error:8.3f}   {gx:7.2f} {gy:5.2f} {gyaw:5.2f}")
    rows.append(f"commands: falls_per_min={overall.falls_per_minute:.3f} speed_err={overall.speed_error:.3f} "
                f"yaw_err={overall.yaw_error:.3f}")
    return "\n".join(rows)


def to_dict(results: list[CommandResult], overall: CommandResult) -> dict:
    return {"commands": {r.name: {"command": list(r.command), **r.rates()} for r in results}, "all": overall.rates()}


# The teacher's take nearest "forward 0.5": the train split's forward walk (0.64 m/s on average) with strides
# x0.75 at its cadence (MotionClip.strided)
TEACHER_WALK = ("walk_forward_loop_002__A022", 0.75)


@torch.no_grad()
def teacher_reference(proxy, worlds: int = 4, seconds: float = 20.0, randomize: bool = False, seed: int = 1234,
                      settle_s: float = SETTLE_S, walk: tuple[str, float] = TEACHER_WALK,
                      library: MotionLibrary | None = None) -> dict[str, float]:
    """What the teacher does on the clips nearest two commands, judged as the commands are: falls per
    world-minute tracking the standing clip (a fallen world reset to standing, as above), and, tracking
    ``walk`` (a clip of the train split, or of ``library``, with strides x its factor) from its start, its
    mean velocity from ``settle_s`` and the mean |v_xy - (v, 0)| against that mean's forward speed v: the gait's
    own swing, which a commanded speed error cannot go below. ``proxy`` is a ``ProxyPolicy``."""
    stand = MotionLibrary([standing_clip(seconds + 1.0)])
    env = make_eval_env(stand, proxy.config.env, randomize=randomize, repeats=worlds, seed=seed,
                        success_distance=float("inf"))
    zero = torch.zeros(worlds, dtype=torch.long)
    falls = 0
    env.reset_to(torch.arange(worlds), zero, torch.zeros(worlds))
    try:
        for _ in range(int(round(seconds / env.dt))):
            result = env.step_targets(env.action_to_target(proxy.act(env.privileged_observation())),
                                      auto_reset=False, with_reward=False)
            down = fallen(result) | result.unstable
            falls += int(down.sum())
            if down.any():
                idx = torch.nonzero(down).squeeze(-1)
                env.reset_to(idx, zero[idx], env.times[idx])
    finally:
        env.close()
    name, factor = walk
    split = library if library is not None else MotionLibrary.from_split("train")
    clip = split.clips[split.clip_index(name)].strided(factor)
    env = make_eval_env(MotionLibrary([clip]), proxy.config.env, randomize=randomize, repeats=worlds, seed=seed,
                        success_distance=float("inf"))
    env.reset_to(torch.arange(worlds), zero, torch.zeros(worlds))
    velocities, upright = [], torch.ones(worlds, dtype=torch.bool)
    try:
        for step in range(int(clip.duration / env.dt) - 1):
            result = env.step_targets(env.action_to_target(proxy.act(env.privileged_observation())),
                                      auto_reset=False, with_reward=False)
            upright &= ~(fallen(result) | result.unstable)
            if step * env.dt >= settle_s:
                velocities.append(planar_velocity(result.robot.root_quat, result.robot.root_lin_vel)[upright])
    finally:
        env.close()
    v = torch.cat(velocities) if velocities else torch.full((1, 2), float("nan"))
    speed = float(v[:, 0].mean())
    error = float((v - torch.tensor([speed, 0.0])).norm(dim=-1).mean())
    return {"stand_falls_per_min": falls / (worlds * seconds / 60.0), "walk": f"{name} strides x{factor:g}",
            "walk_speed": speed, "walk_speed_err": error}


def teacher_line(reference: dict[str, float]) -> str:
    return (f"teacher: standing {reference['stand_falls_per_min']:.2f} falls/min; walking {reference['walk']} at "
            f"{reference['walk_speed']:.2f} m/s, speed_err={reference['walk_speed_err']:.3f} against that speed")

