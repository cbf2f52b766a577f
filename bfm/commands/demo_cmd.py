"""`bfm demo ...`: the simulator tracking a clip headless, printing what it did."""

from __future__ import annotations

import time

import torch

from bfm.commands.motions_cmd import resolve_clip


def track(clip: str = "walk_forward_loop_002__A022", seconds: float = 5.0, num_envs: int = 4,
          randomize: bool = False) -> int:
    """Play a clip in the batched simulator and report tracking error and falls.

    With no trained policy yet, the worlds hold PD targets at the reference's joint positions
    (reference-anchored action zero): soft gains make that drift, which this demo shows.

    Args:
        clip: A fetched clip's name or a path to a clip file.
        seconds: Simulated seconds to run.
        num_envs: Worlds stepped together (each starts the clip at a different time).
        randomize: Turn on domain randomisation (Table II).
    """
    from bfm.motion.library import MotionLibrary
    from bfm.sim.env import EnvConfig, TrackingEnv, mean_link_distance
    from bfm.sim.randomization import RandomizationConfig

    lib = MotionLibrary.from_files([resolve_clip(clip)])
    cfg = EnvConfig(num_envs=num_envs, randomization=RandomizationConfig(enabled=randomize))
    env = TrackingEnv(cfg, lib)
    starts = torch.linspace(0, max(lib.duration[0].item() - seconds, 0.0), num_envs)
    env.reset_to(torch.arange(num_envs), torch.zeros(num_envs, dtype=torch.long), starts)
    steps = int(seconds / env.dt)
    falls, wall = 0, time.perf_counter()
    print(f"tracking '{lib.names[0]}' ({lib.duration[0]:.1f} s) with {num_envs} worlds for {seconds} s")
    for k in range(1, steps + 1):
        result = env.step(torch.zeros(num_envs, 23))
        falls += int(result.terminated.sum())
        if k % int(1.0 / env.dt) == 0:
            err = mean_link_distance(result.robot, result.ref).mean().item() * 1000
            print(f"  t={k * env.dt:4.1f} s  mean link error {err:6.1f} mm  reward {result.reward.mean():5.2f}  "
                  f"terminations so far {falls}")
    wall = time.perf_counter() - wall
    print(f"done: {steps * num_envs} world-steps in {wall:.2f} s ({steps * num_envs / wall:.0f} steps/s), "
          f"{falls} terminations (mean link distance > {env.termination.distance:.2f} m)")
    env.close()
    return 0
