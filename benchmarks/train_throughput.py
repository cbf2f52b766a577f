"""PPO training throughput of the proxy agent, and where its time goes, beside the simulator's own speed.

In one process: a few PPO iterations of the real trainer (default config unless overridden), timing
physics (the rollout call), observations, rewards and resets (the rest of the env step), policy
inference and the network update; then the bare simulator (env steps with zero actions) and raw
mujoco.rollout over the same states, for the same N.

    python benchmarks/train_throughput.py [--num-envs 256 1024] [--iterations 2] [--rounds 3]
        [--precision off on] [--trainer ppo|dagger] [--epochs E]

Each measurement is ``rounds`` rounds of ``iterations`` timed iterations, each round followed by the env alone
and raw physics: the speed of a shared host moves by up to 2x between runs a minute apart, so every ratio is
taken within its round and the medians over rounds are printed.

With two precisions (fp32 "off", bf16 autocast "on") it trains both in the same run and prints the
speed-up of the bf16 update beside the fp32 one; with several world counts, each one's training
throughput beside the first's (a larger N amortises the per-step tensor work over more worlds). The last
line, ``training/raw: N=256 R1 N=1024 R2`` (``dagger training/raw: ...`` with ``--trainer dagger``), is the
default recipe's ratio to raw physics. Both trainers run as their train commands do (compiled tensor ops).
"""

from __future__ import annotations

import collections
import dataclasses
import statistics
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


def main(num_envs: tuple[int, ...] = (256,), iterations: int = 2, rounds: int = 3,
         precision: tuple[Literal["off", "on", "auto"], ...] = ("off", "on"),
         trainer: Literal["ppo", "dagger"] = "ppo", epochs: int | None = None) -> None:
    """Training samples per second and where an iteration's time goes, per world count and update precision.

    Args:
        num_envs: World counts to measure, in this order (each with every precision).
        iterations: Training iterations timed per round.
        rounds: Rounds per measurement (training, then the env alone and raw physics); medians are printed.
        precision: Update precision(s) to measure, in this order.
        trainer: ``ppo``: the proxy's PPO (``bfm train proxy``); ``dagger``: the BFM's distillation from the
            shipped proxy (``bfm train bfm``), with the config each command trains with by default.
        epochs: The update's passes over each iteration's samples (default: the trainer's recipe).
    """
    if iterations < 1 or rounds < 1 or (epochs is not None and epochs < 1):
        raise SystemExit("--iterations, --rounds and --epochs must be at least 1")
    if "on" in precision and not mixed_precision_enabled("auto"):
        print("this CPU reports no bf16 support: measuring fp32 only")
        precision = ("off",)
    measure_one = measure if trainer == "ppo" else measure_dagger
    fps, ratios = {}, {}
    for n in num_envs:
        for p in precision:
            fps[n, p], ratios[n, p] = measure_one(n, iterations, rounds, p, epochs)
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
    step = env.backend.step
    recorder = sim_throughput.RecordingBackend(env)
    env.backend.step = recorder
    try:
        sim_fps = sim_throughput.env_steps(env, 50)
    finally:
        env.backend.step = step  # training goes on in the next round without the recorder
    return sim_fps, sim_throughput.raw_rollout(env, recorder.records)


@dataclasses.dataclass
class Rounds:
    """Medians over rounds of training throughput, the env alone and raw physics, and each round's ratio."""

    fps: float
    sim_fps: float
    raw_fps: float
    ratios: list[float]  # each round's training / raw, from measurements seconds apart
    totals: collections.Counter  # the timers' seconds over all rounds' training
    seconds: float  # all rounds' training time

    @property
    def ratio(self) -> float:
        return statistics.median(self.ratios)


def timed_rounds(trainer, timers: Timers, rounds: int, iterations: int, samples_per_iteration: int) -> Rounds:
    """``rounds`` times: ``iterations`` timed training iterations, then the env alone and raw physics."""
    rates, sims, raws = [], [], []
    totals: collections.Counter = collections.Counter()
    seconds = 0.0
    for _ in range(rounds):
        timers.totals.clear()
        start = time.perf_counter()
        trainer.train(iterations, progress=False)
        elapsed = time.perf_counter() - start
        totals.update(timers.totals)  # before the env-only runs below add to the counters
        seconds += elapsed
        sim_fps, raw_fps = env_and_raw(trainer.env)
        rates.append(iterations * samples_per_iteration / elapsed)
        sims.append(sim_fps)
        raws.append(raw_fps)
    ratios = [rate / raw for rate, raw in zip(rates, raws, strict=True)]
    return Rounds(statistics.median(rates), statistics.median(sims), statistics.median(raws), ratios, totals, seconds)


def print_rates(label: str, r: Rounds) -> None:
    print(f"{label + ':':17s}{r.fps:8.0f} env steps/s (median of {len(r.ratios)} rounds)")
    print(f"{'env alone:':17s}{r.sim_fps:8.0f} env steps/s (zero actions, observations, rewards, resets)")
    print(f"{'raw rollout:':17s}{r.raw_fps:8.0f} env steps/s (same states and controls)")
    print(f"ratios: training / env {r.fps / r.sim_fps:.2f}, training / raw {r.ratio:.2f} (rounds: "
          + " ".join(f"{x:.2f}" for x in r.ratios) + ")")


def measure(num_envs: int, iterations: int, rounds: int, precision: str, epochs: int | None = None
            ) -> tuple[float, float]:
    base = compiled(ProxyTrainConfig())
    base = dataclasses.replace(base, env=dataclasses.replace(base.env, num_envs=num_envs))
    ppo = dataclasses.replace(base.ppo, mixed_precision=precision,
                              num_learning_epochs=epochs or base.ppo.num_learning_epochs)
    config = dataclasses.replace(base, ppo=ppo)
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
        r = timed_rounds(trainer, timers, rounds, iterations, config.env.num_envs * config.ppo.num_steps_per_env)
    print(f"\n== update precision {precision}: N={config.env.num_envs}, {rounds} x {iterations} PPO iterations "
          f"of {config.ppo.num_steps_per_env} steps, {config.ppo.num_learning_epochs} epochs")
    print_rates("PPO training", r)
    t, total = r.totals, r.seconds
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
    return r.fps, r.ratio


def measure_dagger(num_envs: int, iterations: int, rounds: int, precision: str, epochs: int | None = None
                   ) -> tuple[float, float]:
    """The BFM's DAgger iterations (default config, mining off) timed by part, beside the env and raw physics."""
    from bfm.foundation.dagger import DAggerTrainer

    base = compiled(BFMTrainConfig())
    dagger = dataclasses.replace(base.dagger, mixed_precision=precision,
                                 num_learning_epochs=epochs or base.dagger.num_learning_epochs)
    config = dataclasses.replace(base, env=dataclasses.replace(base.env, num_envs=num_envs), dagger=dagger,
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
        r = timed_rounds(trainer, timers, rounds, iterations, num_envs * config.dagger.num_steps_per_env)
    print(f"\n== update precision {precision}: N={num_envs}, {rounds} x {iterations} DAgger iterations "
          f"of {config.dagger.num_steps_per_env} steps, {config.dagger.num_learning_epochs} epochs")
    print_rates("DAgger training", r)
    t, total = r.totals, r.seconds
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
    return r.fps, r.ratio


if __name__ == "__main__":
    tyro.cli(main)
