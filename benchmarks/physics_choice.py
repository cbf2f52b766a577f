"""Choose collision geometry, solver settings and timestep by speed and by fidelity, measured together.

Fidelity: from reference states sampled over the training clips, each candidate plays the clip through
the PD actuators (targets = the reference's next joint positions) for a short window, and we compare its
tracked-body positions and foot contacts with a high-fidelity simulation (full foot geometry, 1 kHz,
many solver iterations) run from the same states. Speed: control steps per second of the batched
backend (N worlds, 2 threads) on the same states.

    python benchmarks/physics_choice.py [--num-envs 128] [--window-s 0.5]
"""

from __future__ import annotations

import time

import numpy as np
import torch
import tyro

from bfm.motion.library import MotionLibrary
from bfm.robot import G1
from bfm.rotations import quat_rotate_inverse
from bfm.sim.backend import MujocoRolloutBackend
from bfm.sim.model import PhysicsConfig, build_model, sensor_layout

CANDIDATES = {
    "reference (full feet, 1 kHz, 50 it)": PhysicsConfig(timestep=0.001, decimation=20, foot_geometry="full",
                                                          self_collision=True, solver_iterations=50,
                                                          line_search_iterations=50),
    "shipped (full feet, 200 Hz, 10 it, self-coll)": PhysicsConfig(foot_geometry="full", self_collision=True,
                                                                   solver_iterations=10, line_search_iterations=20),
    "full feet, no self-coll, 4 it": PhysicsConfig(foot_geometry="full", solver_iterations=4,
                                                   line_search_iterations=8),
    "two capsules, 10 it": PhysicsConfig(foot_geometry="two_capsules", solver_iterations=10,
                                         line_search_iterations=20),
    "two capsules, 4 it": PhysicsConfig(foot_geometry="two_capsules", solver_iterations=4,
                                        line_search_iterations=8),
    "four spheres, 4 it": PhysicsConfig(foot_geometry="four_spheres", solver_iterations=4,
                                        line_search_iterations=8),
    "two capsules, 100 Hz x2, 4 it": PhysicsConfig(timestep=0.01, decimation=2, foot_geometry="two_capsules",
                                                   solver_iterations=4, line_search_iterations=8),
}


def reference_states(lib: MotionLibrary, n: int, window_s: float, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    ids = lib.sample_clips(n, gen)
    times = lib.sample_times(ids, gen, end_margin=window_s + 0.1)
    ref = lib.state(ids, times)
    qpos = np.concatenate([ref.root_pos, ref.root_quat, ref.joint_pos], 1)
    qvel = np.concatenate([ref.root_lin_vel, quat_rotate_inverse(ref.root_quat, ref.root_ang_vel), ref.joint_vel], 1)
    return ids, times, qpos.astype(np.float64), qvel.astype(np.float64)


def play(config: PhysicsConfig, lib, ids, times, qpos, qvel, window_s: float):
    """Play each window through the PD actuators; return body positions and contacts per control step."""
    layout = sensor_layout()
    model = build_model(config)
    backend = MujocoRolloutBackend(model, len(ids), nthread=2)
    backend.set_state(np.arange(len(ids)), qpos, qvel)
    steps = int(round(window_s / 0.02))
    bodies, contacts = [], []
    start = time.perf_counter()
    for k in range(steps):
        target = lib.state(ids, times + (k + 1) * 0.02).joint_pos.numpy()
        backend.step(target, None, config.decimation)
        bodies.append(backend.sensordata[:, layout.body_pos].reshape(len(ids), -1, 3).copy())
        contacts.append(backend.sensordata[:, layout.foot_force] > 1.0)
    elapsed = time.perf_counter() - start
    backend.close()
    return np.stack(bodies, 1), np.stack(contacts, 1), steps * len(ids) / elapsed


def main(num_envs: int = 128, window_s: float = 0.5) -> None:
    """Speed and fidelity of each candidate physics setting against a high-fidelity simulation.

    Args:
        num_envs: Reference states (worlds) played per candidate.
        window_s: Seconds each state is played.
    """
    lib = MotionLibrary.from_split("train")
    ids, times, qpos, qvel = reference_states(lib, num_envs, window_s)
    steps = int(round(window_s / 0.02))
    ref_bodies = torch.stack(
        [lib.state(ids, times + (k + 1) * 0.02).body_pos for k in range(steps)], 1).numpy()
    results = {name: play(cfg, lib, ids, times, qpos, qvel, window_s) for name, cfg in CANDIDATES.items()}
    truth_bodies, truth_contacts, _ = results[next(iter(CANDIDATES))]
    _, _, baseline_speed = results["shipped (full feet, 200 Hz, 10 it, self-coll)"]
    print(f"N={num_envs} windows of {window_s} s from reference states, PD on the reference joints; "
          f"{len(G1.tracked_bodies)} tracked bodies")
    print(f"{'candidate':48s} {'steps/s':>8s} {'x shipped':>9s} {'vs truth mm':>11s} {'vs ref mm':>9s} "
          f"{'contact agree':>13s}")
    for name, (bodies, contacts, speed) in results.items():
        vs_truth = np.linalg.norm(bodies - truth_bodies, axis=-1).mean() * 1000
        vs_ref = np.linalg.norm(bodies - ref_bodies, axis=-1).mean() * 1000
        agree = (contacts == truth_contacts).mean()
        print(f"{name:48s} {speed:8.0f} {speed / baseline_speed:9.2f} {vs_truth:11.1f} {vs_ref:9.1f} {agree:13.3f}")


if __name__ == "__main__":
    tyro.cli(main)
