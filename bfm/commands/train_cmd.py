"""`bfm train ...` and `bfm eval ...`."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

from tyro.conf import Positional

from bfm.proxy.config import ProxyTrainConfig


def train_proxy(config: ProxyTrainConfig = ProxyTrainConfig(), log_dir: Path = Path("runs/proxy"),
                iterations: int = 1000, resume: bool = False, progress: bool = True) -> int:
    """Train the proxy agent with PPO (resumable; TensorBoard logs under LOG_DIR/tb).

    Args:
        config: The training configuration (env, PPO, mining).
        log_dir: Run folder: checkpoints/, tb/, progress.jsonl, mining.jsonl, filtered_clips.json.
        iterations: PPO iterations to run in this call (each num_envs x num_steps_per_env samples).
        resume: Continue from LOG_DIR/checkpoints/latest.pt (with the config stored there).
        progress: Show a progress bar.
    """
    from bfm.proxy.trainer import ProxyTrainer

    if resume:
        latest = log_dir / "checkpoints" / "latest.pt"
        if not latest.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {latest}")
        import torch

        from bfm.configs import from_dict

        config = from_dict(ProxyTrainConfig, torch.load(latest, map_location="cpu", weights_only=False)["config"])
    trainer = ProxyTrainer(config, log_dir)
    if resume:
        trainer.resume_latest()
        print(f"resumed at iteration {trainer.iteration} ({trainer.env_steps} env steps)")
    (log_dir / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2))
    trainer.train(iterations, progress=progress)
    print(f"iteration {trainer.iteration}, {trainer.env_steps} env steps, {trainer.wall_time / 3600:.2f} h")
    return 0


def export_proxy(run: Positional[Path], output: Path = Path("checkpoints/proxy/proxy.pt")) -> int:
    """Write the deployable proxy actor (weights, normaliser, config) from a run's latest checkpoint.

    Args:
        run: The training run folder (with checkpoints/latest.pt).
        output: Where to write the small policy file.
    """
    from bfm.proxy.policy import ProxyPolicy

    policy = ProxyPolicy.load(run / "checkpoints" / "latest.pt")
    policy.save(output)
    print(f"wrote {output} ({output.stat().st_size / 1e6:.1f} MB)")
    return 0


def eval_proxy(checkpoint: Positional[Path], split: Literal["train", "test", "all"] = "train",
               randomize: Literal["off", "on", "both"] = "both", repeats: int = 1,
               output: Path | None = None) -> int:
    """Track every clip of a split from its start with the proxy; print success and the paper's metrics.

    Args:
        checkpoint: A proxy policy file or training checkpoint.
        split: Which clips.
        randomize: Domain randomisation off, on, or both (two tables).
        repeats: Worlds per clip (with randomisation, each draws other dynamics).
        output: Also write the results as JSON here.
    """
    from bfm.evaluation import evaluate, make_eval_env
    from bfm.motion.library import MotionLibrary
    from bfm.proxy.policy import ProxyPolicy

    policy = ProxyPolicy.load(checkpoint)
    library = MotionLibrary.from_split(split)
    results = {}
    for setting in (("off", "on") if randomize == "both" else (randomize,)):
        env = make_eval_env(library, policy.config.env, randomize=setting == "on", repeats=repeats)
        result = evaluate(policy, env, repeats=repeats)
        env.close()
        print(result.table(f"proxy on {split}, randomisation {setting}"))
        print()
        results[setting] = result.to_dict()
    if output is not None:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps(results, indent=2))
    return 0


COMMANDS = {"proxy": train_proxy, "export-proxy": export_proxy}
EVAL_COMMANDS = {"proxy": eval_proxy}
