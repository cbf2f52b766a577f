"""PPO training throughput of the proxy agent, and where its time goes, beside the simulator's own speed.

In one process: a few PPO iterations of the real trainer (default config unless overridden), timing
physics (the rollout call), observations, rewards and resets (the rest of the env step), policy
inference and the network update; then the bare simulator (env steps with zero actions) and raw
mujoco.rollout over the same states, for the same N.

    python benchmarks/train_throughput.py [--num-envs 256 1024] [--iterations 5] [--precision off on]
        [--trainer ppo|dagger]

With two precisions (fp32 "off", bf16 autocast "on") it trains both in the same run and prints the
speed-up of the bf16 update beside the fp32 one; with several world counts, each one's training
throughput beside the first's (a larger N amortises the per-step tensor work over more worlds). The last
line, ``training/raw: N=256 R1 N=1024 R2`` (``dagger training/raw: ...`` with ``--trainer dagger``), is the
default recipe's ratio to raw physics. Both trainers run as their train commands do (compiled tensor ops).
"""

from __future__ import annotations

import collections
import dataclasses
import tempfile
import time
from typing import Literal

import sim_throughput  # same folder
import tyro

from bfm.commands.train_cmd import compiled
from bfm.foundation.config import BFMTrainConfig
from bfm.proxy.config import ProxyTrainConfig, mixed_precision_enabled
from bfm.proxy.trainer import ProxyTrainer
from bfm.sim import env as env_module

PROXY = "checkpoints/proxy/proxy.pt"  # the teacher the shipped BFM is distilled from


class Timers:
    def __init__(self) -> None:
        self.totals: collections.Counter = collections.Counter()

    def wrap(self, owner, name: str, label: str):
        original = getattr(owner, name)

        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                self.totals[label] += time.perf_counter() - start

        setattr(owner, name, timed)


def main(num_envs: tuple[int, ...] = (256,), iterations: int = 5,
         precision: tuple[Literal["off", "on", "auto"], ...] = ("off", "on"),
         trainer: Literal["ppo", "dagger"] = "ppo") -> None:
    """Training samples per second and where an iteration's time goes, per world count and update precision.

    Args:
        num_envs: World counts to measure, in this order (each with every precision).
        iterations: Iterations timed per measurement.
        precision: Update precision(s) to measure, in this order.
        trainer: ``ppo``: the proxy's PPO (``bfm train proxy``); ``dagger``: the BFM's distillation from the
            shipped proxy (``bfm train bfm``), with the config each command trains with by default.
    """
    if "on" in precision and not mixed_precision_enabled("auto"):
        print("this CPU reports no bf16 support: measuring fp32 only")
        precision = ("off",)
    fps, ratios = {}, {}
    for n in num_envs:
        for p in precision:
            fps[n, p], ratios[n, p] = (measure if trainer == "ppo" else measure_dagger)(n, iterations, p)
    for n in num_envs:
        if (n, "off") in fps and (n, "on") in fps:
            on, off = fps[n, "on"], fps[n, "off"]
            print(f"\nN={n}: bf16 update vs fp32: training throughput x{on / off:.2f} "
                  f"({on:.0f} vs {off:.0f} env steps/s)")
    first = num_envs[0]
    for n in num_envs[1:]:
        for p in precision:
            a, b = fps[n, p], fps[first, p]
            print(f"\nupdate precision {p}: N={n} vs N={first}: training throughput "
                  f"x{a / b:.2f} ({a:.0f} vs {b:.0f} env steps/s)")
    # the default recipe: the precision "auto" picks on this CPU
    default = "on" if mixed_precision_enabled("auto") else "off"
    chosen = default if any(p == default for _, p in ratios) else precision[0]
    label = "training/raw" if trainer == "ppo" else "dagger training/raw"
    print(f"\n{label}: " + " ".join(f"N={n} {ratios[n, chosen]:.2f}" for n in num_envs if (n, chosen) in ratios))


def env_and_raw(env) -> tuple[float, float]:
    """The trained env alone (zero actions) and raw mujoco.rollout over the states and controls it saw."""
    recorder = sim_throughput.RecordingBackend(env)
    env.backend.step = recorder
    sim_fps = sim_throughput.env_steps(env, 50)
    return sim_fps, sim_throughput.raw_rollout(env, recorder.records)


def print_rates(label: str, fps: float, sim_fps: float, raw_fps: float) -> None:
    print(f"{label + ':':17s}{fps:8.0f} env steps/s")
    print(f"{'env alone:':17s}{sim_fps:8.0f} env steps/s (zero actions, observations, rewards, resets)")
    print(f"{'raw rollout:':17s}{raw_fps:8.0f} env steps/s (same states and controls)")
    print(f"ratios: training / env {fps / sim_fps:.2f}, training / raw {fps / raw_fps:.2f}")


def measure(num_envs: int, iterations: int, precision: str) -> tuple[float, float]:
    base = compiled(ProxyTrainConfig())
    base = dataclasses.replace(base, env=dataclasses.replace(base.env, num_envs=num_envs))
    config = dataclasses.replace(base, ppo=dataclasses.replace(base.ppo, mixed_precision=precision))
    timers = Timers()
    with tempfile.TemporaryDirectory() as tmp:
        trainer = ProxyTrainer(config, tmp)
        timers.wrap(trainer.env, "step_targets", "env step")
        timers.wrap(trainer.env.backend, "step", "physics (rollout)")
        timers.wrap(trainer.env, "reset_to", "resets (RSI, randomisation)")
        timers.wrap(env_module, "compute_reward", "rewards")
        timers.wrap(trainer.env, "privileged_observation", "observations")
        timers.wrap(trainer.alg, "act", "policy inference")
        timers.wrap(trainer.alg, "update", "network update")
        timers.wrap(trainer.alg, "compute_returns", "returns (GAE)")
        trainer.train(1, progress=False)  # compilation of the env's tensor work happens here, untimed
        timers.totals.clear()
        start = time.perf_counter()
        trainer.train(iterations, progress=False)
        total = time.perf_counter() - start
        measured = dict(timers.totals)  # before the env-only runs below add to the counters
        samples = iterations * config.env.num_envs * config.ppo.num_steps_per_env
        sim_fps, raw_fps = env_and_raw(trainer.env)
    print(f"\n== update precision {precision}: N={config.env.num_envs}, {iterations} PPO iterations "
          f"of {config.ppo.num_steps_per_env} steps")
    print_rates("PPO training", samples / total, sim_fps, raw_fps)
    t = collections.Counter(measured)
    inside_env = t["physics (rollout)"] + t["resets (RSI, randomisation)"] + t["rewards"]
    shares = {
        "physics (mujoco.rollout)": t["physics (rollout)"],
        "resets (RSI, randomisation)": t["resets (RSI, randomisation)"],
        "rewards and termination": t["rewards"],
        "env bookkeeping (state, history)": t["env step"] - inside_env,
        "observations": t["observations"],
        "policy inference": t["policy inference"],
        "network update": t["network update"],
        "returns (GAE)": t["returns (GAE)"],
    }
    shares["other (storage, logging)"] = total - sum(shares.values())
    print("share of training time:")
    for label, seconds in shares.items():
        print(f"  {label:34s} {seconds / total:6.1%}")
    return samples / total, samples / total / raw_fps


def measure_dagger(num_envs: int, iterations: int, precision: str) -> tuple[float, float]:
    """The BFM's DAgger iterations (default config, mining off) timed by part, beside the env and raw physics."""
    from bfm.foundation.dagger import DAggerTrainer

    base = compiled(BFMTrainConfig())
    config = dataclasses.replace(base, env=dataclasses.replace(base.env, num_envs=num_envs),
                                 dagger=dataclasses.replace(base.dagger, mixed_precision=precision),
                                 mining=dataclasses.replace(base.mining, enabled=False))
    timers = Timers()
    with tempfile.TemporaryDirectory() as tmp:
        trainer = DAggerTrainer(config, PROXY, tmp)
        trainer.train(1, progress=False)  # compilation of the env's tensor work happens here, untimed
        timers.wrap(trainer, "collect", "collect")
        timers.wrap(trainer, "update", "network update")
        timers.wrap(trainer.env, "step_targets", "env step")
        timers.wrap(trainer.env.backend, "step", "physics (rollout)")
        timers.wrap(trainer.env, "reset_to", "resets (RSI, randomisation)")
        timers.wrap(trainer.env, "privileged_observation", "observations")
        timers.wrap(trainer, "_goals", "goals")
        timers.wrap(trainer.env, "keep_reference_near_robot", "reference leash")
        timers.wrap(trainer.proxy, "act", "teacher inference")
        start = time.perf_counter()
        trainer.train(iterations, progress=False)
        total = time.perf_counter() - start
        t = collections.Counter(timers.totals)
        samples = iterations * num_envs * config.dagger.num_steps_per_env
        sim_fps, raw_fps = env_and_raw(trainer.env)
    print(f"\n== update precision {precision}: N={num_envs}, {iterations} DAgger iterations "
          f"of {config.dagger.num_steps_per_env} steps")
    print_rates("DAgger training", samples / total, sim_fps, raw_fps)
    inside_collect = sum(t[k] for k in ("env step", "observations", "goals", "reference leash", "teacher inference"))
    shares = {
        "physics (mujoco.rollout)": t["physics (rollout)"],
        "resets (RSI, randomisation)": t["resets (RSI, randomisation)"],
        "env step, rest (rewards, state)": t["env step"] - t["physics (rollout)"] - t["resets (RSI, randomisation)"],
        "observations, goals, leash": t["observations"] + t["goals"] + t["reference leash"],
        "teacher inference": t["teacher inference"],
        "student inference, storage": t["collect"] - inside_collect,
        "network update": t["network update"],
    }
    shares["other (curricula, logging)"] = total - t["collect"] - t["network update"]
    print("share of training time:")
    for label, seconds in shares.items():
        print(f"  {label:34s} {seconds / total:6.1%}")
    return samples / total, samples / total / raw_fps


if __name__ == "__main__":
    tyro.cli(main)
