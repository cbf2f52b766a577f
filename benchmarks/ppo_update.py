"""One PPO minibatch step of the proxy's networks, eager beside ``torch.compile``, in one run.

The step is what rsl-rl's update does per minibatch: the proxy's actor and critic (``bfm.proxy.policy``,
``PPOConfig``'s widths, input normalisers) forward on the 1104-dim privileged observation, the Gaussian log-
probability, the clipped surrogate and the value loss, backward and an Adam step, under bf16 autocast where
the CPU has it (as ``mixed_precision`` "auto" trains). Rounds of eager and compiled steps alternate, so both
see the same machine; medians.

    python benchmarks/ppo_update.py [--rows 1536 6144] [--threads 1] [--steps 12]
"""

from __future__ import annotations

import statistics
import time

import torch
import tyro
from tensordict import TensorDict

from bfm.proxy.config import PPOConfig, mixed_precision_enabled
from bfm.proxy.policy import build_actor, build_critic
from bfm.robot import G1

OBS_DIM = 1104  # the proxy's privileged observation


def main(rows: tuple[int, ...] = (1536, 6144), threads: int = 1, steps: int = 12, rounds: int = 2) -> None:
    """Milliseconds per minibatch step, eager and compiled, per minibatch size.

    Args:
        rows: Minibatch sizes (N=256 and N=1024 worlds x 24 steps / 4 minibatches by default).
        threads: torch threads.
        steps: Steps timed per round and mode (the first third are warm-up).
        rounds: Alternating rounds of each mode.
    """
    torch.set_num_threads(threads)
    ppo = PPOConfig()
    actor, critic = build_actor(OBS_DIM, ppo), build_critic(OBS_DIM, ppo)
    optimizer = torch.optim.Adam([*actor.parameters(), *critic.parameters()], lr=1e-5)
    bf16 = mixed_precision_enabled("auto")

    def loss_of(obs, actions, old_log_prob, advantages, returns, std):
        obs = TensorDict({"policy": obs}, batch_size=[obs.shape[0]])
        mean, value = actor(obs), critic(obs).squeeze(-1)
        log_prob = torch.distributions.Normal(mean, std).log_prob(actions).sum(-1)
        ratio = torch.exp(log_prob - old_log_prob)
        clipped = torch.clamp(ratio, 1 - ppo.clip_param, 1 + ppo.clip_param)
        surrogate = -torch.min(ratio * advantages, clipped * advantages).mean()
        return surrogate + ppo.value_loss_coef * (returns - value).pow(2).mean()

    modes = {"eager": loss_of, "compiled": torch.compile(loss_of)}
    print(f"bf16 autocast: {'on' if bf16 else 'off (no bf16 on this CPU)'}; {threads} thread(s)")
    for n in rows:
        batch = (torch.randn(n, OBS_DIM), torch.randn(n, G1.num_joints), torch.randn(n), torch.randn(n), torch.randn(n),
                 torch.full((G1.num_joints,), ppo.init_noise_std))
        times: dict[str, list[float]] = {name: [] for name in modes}
        for _ in range(rounds):
            for name, loss_fn in modes.items():
                for i in range(steps):
                    start = time.perf_counter()
                    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                        loss = loss_fn(*batch)
                    optimizer.zero_grad()
                    loss.backward()
                    optimizer.step()
                    if i >= steps // 3:
                        times[name].append(time.perf_counter() - start)
        eager, compiled = (statistics.median(times[name]) for name in modes)
        print(f"rows {n:5d}: eager {eager * 1e3:6.1f} ms, compiled {compiled * 1e3:6.1f} ms, "
              f"compiled vs eager x{eager / compiled:.2f}")


if __name__ == "__main__":
    tyro.cli(main)
