"""Which term of the Table II randomisation costs a proxy which clips: the same clips and seeds evaluated
with randomisation off, with each group of terms alone (dynamics: CoM offset, link masses, friction, PD
gains; torque injection; pushes) and with all of it, side by side.

    python scripts/probe_randomization.py checkpoints/proxy/proxy.pt sideway walk_forward --repeats 4

Clips are the training-split clips (or those of --motion-dir) whose names contain any of the given
substrings (all of them when none is given). Each cell: the share of worlds that tracked the clip to its end, and the mean steps
survived. Session 6 ran it on the two sidesteps (the proxy model card).

``--failures`` also lists every world that failed under a setting with pushes: the step, the steps since its
last push, the root height over the reference's (a fall reads well below 1), the root's planar offset from
the reference and the link distance with both roots moved onto each other (the pose error alone): is a
pushed world lost by falling or by drifting off the reference's path?
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from bfm.evaluation import evaluate, make_eval_env, steps_to_end
from bfm.motion.library import MotionLibrary, split_paths
from bfm.proxy.policy import ProxyPolicy
from bfm.sim.randomization import RandomizationConfig

def settings(trained: RandomizationConfig) -> dict[str, RandomizationConfig | None]:
    """Off, each group of terms alone, all: the ranges are the policy's training ones, as `bfm eval proxy
    --randomize on` uses them (the defaults where it trained without randomisation)."""
    full = trained if trained.enabled else RandomizationConfig()
    return {
        "off": None,
        "dynamics": dataclasses.replace(full, randomize_torque=False, randomize_pushes=False),
        "torque": dataclasses.replace(full, randomize_dynamics=False, randomize_pushes=False),
        "pushes": dataclasses.replace(full, randomize_dynamics=False, randomize_torque=False),
        "all": dataclasses.replace(full, randomize_dynamics=True, randomize_torque=True, randomize_pushes=True),
    }


class FailureRecorder:
    """``evaluate``'s on_step hook: the state of each world at the step it first terminated before its clip's end."""

    def __init__(self, num_envs: int):
        self.finished = torch.zeros(num_envs, dtype=torch.bool)
        self.rows: list[dict] = []

    def __call__(self, env, result) -> None:
        robot, ref = result.robot, result.ref
        durations = env.library.duration[env.clip_ids]
        for i in torch.nonzero(result.terminated & ~self.finished).flatten().tolist():
            last = int(env.last_push_step[i])
            step = int(env.episode_steps[i])
            pose = ((robot.body_pos[i] - robot.root_pos[i]) - (ref.body_pos[i] - ref.root_pos[i])).norm(dim=-1).mean()
            self.rows.append(dict(
                clip=env.library.names[int(env.clip_ids[i])], step=step,
                steps_since_push=step - last if last >= 0 else None,
                height_ratio=float(robot.root_pos[i, 2] / ref.root_pos[i, 2]),
                root_offset=float((robot.root_pos[i, :2] - ref.root_pos[i, :2]).norm()), pose_distance=float(pose),
            ))
        self.finished |= result.terminated | (env.episode_steps >= steps_to_end(durations, env.dt))


def print_failures(name: str, rows: list[dict]) -> None:
    print(f"\nfailures with {name}: {len(rows)}")
    if not rows:
        return
    print(f"{'clip':40s} {'step':>5s} {'since push':>10s} {'height/ref':>10s} {'root off m':>10s} {'pose m':>7s}")
    for r in sorted(rows, key=lambda r: (r["clip"], r["step"])):
        since = "-" if r["steps_since_push"] is None else str(r["steps_since_push"])
        print(f"{r['clip']:40s} {r['step']:5d} {since:>10s} {r['height_ratio']:10.2f} {r['root_offset']:10.2f} "
              f"{r['pose_distance']:7.2f}")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("clips", nargs="*", help="substrings of clip names (default: every training clip)")
    parser.add_argument("--repeats", type=int, default=4, help="worlds per clip and setting")
    parser.add_argument("--seed", type=int, default=1234)
    parser.add_argument("--motion-dir", type=Path, default=None, help="clips from this folder instead of the training split")
    parser.add_argument("--failures", action="store_true", help="list how each world failed under the settings with pushes")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    torch.set_num_threads(1)  # one world per clip and repeat: tiny matmuls, and the physics pool owns the cores

    policy = ProxyPolicy.load(args.checkpoint)
    paths = [p for p in split_paths("train", args.motion_dir) if not args.clips or any(k in p.name for k in args.clips)]
    if not paths:
        raise SystemExit(f"no training clip matches {args.clips}")
    library = MotionLibrary.from_files(paths)
    columns, failures = {}, {}
    for name, randomization in settings(policy.config.env.randomization).items():
        on = randomization is not None
        env_config = dataclasses.replace(policy.config.env, randomization=randomization) if on else policy.config.env
        repeats = args.repeats if on else 1  # off is deterministic
        env = make_eval_env(library, env_config, randomize=on, repeats=repeats, seed=args.seed)
        recorder = FailureRecorder(env.num_envs) if args.failures and on and randomization.randomize_pushes else None
        result = evaluate(policy, env, repeats=repeats, on_step=recorder)
        env.close()
        if recorder is not None:
            failures[name] = recorder.rows
        columns[name] = {c.clip: (c.success, c.steps) for c in result.clips}
        print(f"evaluated: {name}", flush=True)
    width = max(len(n) for n in library.names)
    print(f"\n{'clip':{width}s}  " + "  ".join(f"{n:>14s}" for n in columns))
    for clip in library.names:
        cells = [f"{columns[n][clip][0]:4.2f} {columns[n][clip][1]:6.0f} st" for n in columns]
        print(f"{clip:{width}s}  " + "  ".join(f"{c:>14s}" for c in cells))
    for name, rows in failures.items():
        print_failures(name, rows)
    return columns


if __name__ == "__main__":
    main()
