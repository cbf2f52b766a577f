"""How far one PPO update moves the proxy policy, per learning rate, from the same weights and rollout.

rsl-rl's adaptive schedule halves the step while KL(old || new) > 2 x desired_kl and never goes below
1e-5. This measures the KL after one full update (every epoch and minibatch) at several fixed learning
rates, each from the same checkpoint and the same collected rollout, so the ratios between them are what
the learning rate alone does:

    python benchmarks/ppo_kl.py RUN/checkpoints/latest.pt [--lr 1e-5 1e-4 1e-3] [--repeats 2]

A training checkpoint restores actor, critic and Adam state; a policy file (checkpoints/proxy/proxy.pt)
restores the actor only (critic and optimiser fresh, as ``--init-from`` does).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile

import torch

from bfm.checkpoints import load_checkpoint
from bfm.configs import from_dict
from bfm.proxy.config import ProxyTrainConfig
from bfm.proxy.policy import CHECKPOINT_KIND
from bfm.proxy.trainer import ProxyTrainer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("--lr", type=float, nargs="+", default=[1e-5, 1e-4, 1e-3])
    parser.add_argument("--repeats", type=int, default=2, help="rollouts per learning rate")
    parser.add_argument("--num-envs", type=int, default=None, help="default: the checkpoint's")
    args = parser.parse_args()

    data = load_checkpoint(args.checkpoint, (CHECKPOINT_KIND, CHECKPOINT_KIND + ".train"), "proxy")
    config = from_dict(ProxyTrainConfig, data["config"])
    env = config.env if args.num_envs is None else dataclasses.replace(config.env, num_envs=args.num_envs)
    config = dataclasses.replace(config, env=env, mining=dataclasses.replace(config.mining, enabled=False))
    trainer = ProxyTrainer(config, tempfile.mkdtemp(prefix="ppo_kl_"))

    def restore() -> None:
        if data["kind"].endswith(".train"):
            trainer.load(args.checkpoint)
        else:
            trainer.init_actor_from(args.checkpoint)

    trainer.alg.schedule = "fixed"  # the learning rate under test, unchanged within the update
    actor, obs = trainer.alg.actor, trainer.vec.get_observations()
    print(f"{'lr':>8}  KL(old || new) after one update, per rollout")
    results = {}
    for lr in args.lr:
        kls = []
        for _ in range(args.repeats):
            restore()
            trainer.set_learning_rate(lr)
            obs, _ = trainer._collect(obs)
            storage = trainer.alg.storage
            observations = storage.observations.flatten(0, 1)
            old = tuple(p.flatten(0, 1) for p in storage.distribution_params)
            trainer.alg.update()
            with torch.no_grad():
                actor(observations, stochastic_output=True)
                kls.append(float(actor.get_kl_divergence(old, actor.output_distribution_params).mean()))
        results[lr] = sum(kls) / len(kls)
        print(f"{lr:8.0e}  " + "  ".join(f"{k:.4f}" for k in kls))
    base = args.lr[0]
    if len(args.lr) > 1:
        print("ratios to lr " + f"{base:.0e}: " + ", ".join(f"{lr:.0e}: {results[lr] / results[base]:.1f}x"
                                                           for lr in args.lr[1:]))


if __name__ == "__main__":
    main()
