"""Throughput of the batched simulator with observations and rewards, beside raw mujoco.rollout physics.

The env runs first (zero actions on reference-anchored targets, so worlds fall and reset as they would
early in training); every physics call's start states and controls are recorded, then bare
mujoco.rollout replays exactly those calls. Same model, N, steps and process; the ratio is env / raw.

    python benchmarks/sim_throughput.py [--num-envs 64 256] [--steps 200] [--rounds 3] [--no-compile]

Two envs per N: eager tensor ops, and with ``compile_tensor_ops`` (torch.compile of the full-batch
observation, goal, reference and history functions; its compilation happens in warm-up steps that are
not timed), as the train commands run it. Raw physics replays the eager env's calls. The last line,
``env/raw: N=64 R1 N=256 R2``, is the compiled env's ratio (the eager one's with --no-compile).
"""

from __future__ import annotations

import dataclasses
import os
import time

import mujoco
import numpy as np
import torch
import tyro
from mujoco import rollout

from bfm.motion.library import MotionLibrary
from bfm.sim.env import EnvConfig, TrackingEnv
from bfm.sim.randomization import RandomizationConfig


class RecordingBackend:
    """Wraps the env's backend and records each rollout's start states and controls."""

    def __init__(self, env: TrackingEnv):
        self.env = env
        self.records: list[tuple[np.ndarray, np.ndarray]] = []
        self._step = env.backend.step

    def __call__(self, ctrl, qfrc, nstep):
        self.records.append((self.env.backend.state.copy(), np.array(ctrl)))
        return self._step(ctrl, qfrc, nstep)


def raw_rollout(env: TrackingEnv, records) -> float:
    """Control steps per second of bare mujoco.rollout over the exact states and controls the env saw."""
    model = env.backend.model
    n, nthread, decimation = env.num_envs, env.backend.nthread, env.cfg.physics.decimation
    runner = rollout.Rollout(nthread=nthread)
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    out_state = np.zeros((n, decimation, records[0][0].shape[1]))
    out_sens = np.zeros((n, decimation, model.nsensordata))
    controls = [np.ascontiguousarray(np.repeat(ctrl[:, None], decimation, axis=1)) for _, ctrl in records]
    start = time.perf_counter()
    for (state, _), ctrl in zip(records, controls, strict=True):
        runner.rollout([model] * n, datas, state, ctrl, nstep=decimation, skip_checks=True,
                       state=out_state, sensordata=out_sens)
    elapsed = time.perf_counter() - start
    runner.close()
    return n * len(records) / elapsed


@torch.no_grad()  # as the trainers' rollouts run (a compiled env would recompile for another grad mode)
def env_steps(env: TrackingEnv, steps: int) -> float:
    """Control steps per second of the env: physics, reward, termination, resets and all observations."""
    action = torch.zeros(env.num_envs, 23)
    start = time.perf_counter()
    for _ in range(steps):
        env.step(action)
        env.privileged_observation()
        env.real_proprio()
        env.control_goal()
    elapsed = time.perf_counter() - start
    return env.num_envs * steps / elapsed


def main(num_envs: tuple[int, ...] = (64, 256), steps: int = 200, rounds: int = 3, randomize: bool = False,
         no_compile: bool = False, torch_threads: int = 1, nthread: int | None = None) -> None:
    """Control steps per second of the env against raw mujoco.rollout, for each world count.

    Args:
        num_envs: World counts to measure.
        steps: Control steps per run.
        rounds: Rounds of (eager env, raw replay, compiled env) per N, interleaved so that a slow spell of
            the machine hits all three; the ratios printed are the medians over rounds.
        randomize: Domain randomisation on in the env.
        no_compile: Measure the eager env only.
        torch_threads: Threads of the env's tensor work (between physics calls, whose threads then wait).
        nthread: Physics threads of the env and of the raw replay (default: one per core).
    """
    torch.set_num_threads(torch_threads)
    lib = MotionLibrary.from_split("train")
    print(f"cores: {os.cpu_count()}; control steps of 4 x 5 ms physics; {steps} steps per run, "
          f"median of {rounds} rounds")
    print(f"{'N':>5s} {'raw rollout steps/s':>20s} {'env steps/s':>12s} {'ratio':>6s} "
          f"{'compiled env steps/s':>21s} {'ratio':>6s}")
    default_ratio = {}
    for n in num_envs:
        cfg = EnvConfig(num_envs=n, randomization=RandomizationConfig(enabled=randomize), nthread=nthread)
        env = TrackingEnv(cfg, lib)
        recorder = RecordingBackend(env)
        env.backend.step = recorder
        compiled_env = None
        if not no_compile:
            compiled_env = TrackingEnv(dataclasses.replace(cfg, compile_tensor_ops=True), lib)
            env_steps(compiled_env, 150)  # compilation (and its cache) happens here, untimed: falls and resets included
        raws, eagers, compileds = [], [], []
        for _ in range(rounds):
            recorder.records.clear()
            eagers.append(env_steps(env, steps))
            raws.append(raw_rollout(env, recorder.records))
            if compiled_env is not None:
                compileds.append(env_steps(compiled_env, steps))
        env.close()
        eager_ratio = float(np.median(np.array(eagers) / np.array(raws)))
        line = f"{n:5d} {np.median(raws):20.0f} {np.median(eagers):12.0f} {eager_ratio:6.2f}"
        default_ratio[n] = eager_ratio
        if compiled_env is not None:
            compiled_env.close()
            compiled_ratio = float(np.median(np.array(compileds) / np.array(raws)))
            line += f" {np.median(compileds):21.0f} {compiled_ratio:6.2f}"
            default_ratio[n] = compiled_ratio
        print(line, flush=True)
    # the env as the train commands run it (compiled tensor ops, bfm.commands.train_cmd.compiled)
    what = "eager" if no_compile else "compiled, as bfm train runs it"
    print(f"env/raw ({what}): " + " ".join(f"N={n} {r:.2f}" for n, r in default_ratio.items()))


if __name__ == "__main__":
    tyro.cli(main)
