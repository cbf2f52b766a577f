"""Training job kinds the studio runs in worker processes.

- ``train_imitation``: a short, real supervised run. Reference state initialisation puts a batch of worlds
  on random frames of the chosen clips; an MLP maps the privileged observation there to the next
  reference frame's joint targets (MSE). The result is a tracker (``ImitationPolicy``) the session can
  load: in effect a learned PD-to-reference, so it does not balance better than no model. It exists so
  that the job system runs real training end to end until residual fine-tuning lands.
- ``train_proxy``: the proxy agent's PPO (``bfm.proxy``) on the chosen clips, resumable.
- ``train_residual``: residual fine-tuning on the frozen BFM (``bfm.residual``) for new clips, resumable.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch
from torch import nn

from bfm.motion.library import MotionLibrary
from bfm.sim.env import EnvConfig, TrackingEnv
from bfm.sim.randomization import RandomizationConfig

IMITATION_KIND = "studio.imitation"


@dataclasses.dataclass(frozen=True)
class ImitationConfig:
    obs_dim: int
    hidden: int = 128
    action_scale: float = 0.25


class ImitationNet(nn.Module):
    def __init__(self, cfg: ImitationConfig, num_joints: int = 23):
        super().__init__()
        self.cfg = cfg
        self.net = nn.Sequential(nn.Linear(cfg.obs_dim, cfg.hidden), nn.ELU(), nn.Linear(cfg.hidden, cfg.hidden),
                                 nn.ELU(), nn.Linear(cfg.hidden, num_joints))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class ImitationPolicy:
    """Tracker: joint targets = standing pose + scale * net(privileged observation)."""

    def __init__(self, net: ImitationNet):
        self.net = net.eval()

    @torch.no_grad()
    def __call__(self, env: TrackingEnv) -> torch.Tensor:
        return env.default_joint_pos + self.net.cfg.action_scale * self.net(env.privileged_observation())

    @classmethod
    def load(cls, path: str | Path) -> ImitationPolicy:
        data = torch.load(path, map_location="cpu", weights_only=False)
        if not isinstance(data, dict) or data.get("kind") != IMITATION_KIND:
            raise ValueError(f"{path} is not an imitation checkpoint")
        net = ImitationNet(ImitationConfig(**data["config"]))
        net.load_state_dict(data["model"])
        return cls(net)


def _env(library: MotionLibrary, batch: int, seed: int) -> TrackingEnv:
    cfg = EnvConfig(num_envs=batch, randomization=RandomizationConfig(enabled=False), nthread=1, seed=seed)
    return TrackingEnv(cfg, library)


def train_imitation(ctx, clips: list[str], steps: int, batch: int, learning_rate: float, hidden: int,
                    save_every: int, seed: int) -> dict:
    torch.manual_seed(seed)
    library = MotionLibrary.from_files(ctx.clip_paths(clips))
    env = _env(library, batch, seed)
    cfg = ImitationConfig(obs_dim=env.privileged_dim, hidden=hidden, action_scale=env.cfg.action_scale)
    net = ImitationNet(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=learning_rate)
    state_path = ctx.job_dir / "train_state.pt"
    step = 0
    if ctx.resume and state_path.exists():
        state = torch.load(state_path, map_location="cpu", weights_only=False)
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        env.generator.set_state(state["env_rng"])
        torch.set_rng_state(state["torch_rng"])
        step = state["step"]
        ctx.log(f"resumed at step {step}")
    ctx.log(f"imitation on {library.names}: {steps} steps of {batch} reference states, obs {cfg.obs_dim}")

    def save_state() -> None:
        tmp = state_path.with_suffix(".tmp")
        torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), "step": step,
                    "env_rng": env.generator.get_state(), "torch_rng": torch.get_rng_state()}, tmp)
        tmp.replace(state_path)

    loss = torch.tensor(float("nan"))
    while step < steps:
        env.reset()  # a fresh batch of reference states
        obs = env.privileged_observation()
        target = (env.ref_next.joint_pos - env.default_joint_pos) / cfg.action_scale
        loss = nn.functional.mse_loss(net(obs), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        ctx.progress(step / steps, f"step {step}/{steps}, loss {loss.item():.4f}", step=step, loss=loss.item())
        if step % save_every == 0:
            save_state()
    save_state()
    out = ctx.job_dir / "imitation.pt"
    torch.save({"kind": IMITATION_KIND, "format": 1, "config": dataclasses.asdict(cfg), "model": net.state_dict(),
                "card": {"clips": library.names, "steps": steps, "final_loss": loss.item()}}, out)
    ctx.register_checkpoint(out, "imitation")
    env.close()
    return {"checkpoint": str(out), "kind": "imitation", "final_loss": loss.item(), "steps": step}


def _ppo_job(ctx, trainer, iterations: int, output: str, kind: str, card: dict) -> dict:
    """Drive a bfm PPO trainer (proxy or residual) one iteration at a time, reporting its progress log."""
    if ctx.resume and trainer.resume_latest():
        ctx.log(f"resumed at iteration {trainer.iteration}")
    while trainer.iteration < iterations:
        trainer.train(1, progress=False)
        lines = (trainer.log_dir / "progress.jsonl").read_text().splitlines()
        stats = json.loads(lines[-1]) if lines else {}
        reward, length = stats.get("reward", float("nan")), stats.get("episode_length", float("nan"))
        ctx.progress(trainer.iteration / iterations,
                     f"iteration {trainer.iteration}/{iterations}, reward {reward:.3f}, episode {length:.0f} steps",
                     step=trainer.iteration, env_steps=trainer.env_steps, reward=reward, episode_length=length)
    out = trainer.policy().save(ctx.job_dir / output, card={**card, "iterations": trainer.iteration})
    ctx.register_checkpoint(out, kind)
    return {"checkpoint": str(out), "kind": kind, "iterations": trainer.iteration}


def train_proxy(ctx, clips: list[str], iterations: int, num_envs: int, seed: int) -> dict:
    from bfm.proxy.config import ProxyTrainConfig
    from bfm.proxy.trainer import ProxyTrainer

    config = ProxyTrainConfig(env=EnvConfig(num_envs=num_envs, seed=seed),
                              run=dataclasses.replace(ProxyTrainConfig().run, seed=seed))
    library = MotionLibrary.from_files(ctx.clip_paths(clips))
    trainer = ProxyTrainer(config, ctx.job_dir / "run", library=library)
    return _ppo_job(ctx, trainer, iterations, "proxy.pt", "proxy", {"clips": library.names})


def train_residual(ctx, clips: list[str], bfm_checkpoint: str | None, iterations: int, num_envs: int,
                   seed: int) -> dict:
    from bfm.residual import ResidualTrainConfig, ResidualTrainer

    if bfm_checkpoint is None:
        raise ValueError("residual fine-tuning needs a BFM checkpoint, and none was given or found")
    defaults = ResidualTrainConfig()
    config = dataclasses.replace(defaults, bfm_checkpoint=bfm_checkpoint, clip=clips[0],
                                 run=dataclasses.replace(defaults.run, seed=seed),
                                 env=dataclasses.replace(defaults.env, num_envs=num_envs, seed=seed))
    library = MotionLibrary.from_files(ctx.clip_paths(clips))
    trainer = ResidualTrainer(config, ctx.job_dir / "run", library=library)
    ctx.log(f"residual on the frozen BFM {bfm_checkpoint} for {library.names}")
    return _ppo_job(ctx, trainer, iterations, "residual.pt", "residual",
                    {"clips": library.names, "bfm": bfm_checkpoint})
