"""t-SNE of the BFM's latents (paper V.C, latent structure).

Latents are collected in motion-tracking mode for standing, walking forward, walking backward and the
left and right sidesteps, then projected to 2-D with openTSNE. The fetched clips have no standing-still
take, so "standing" is a clip built from the G1's default pose.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from bfm.foundation.latent import LatentRule
from bfm.foundation.modes import mode_mask
from bfm.motion.clip import standing_clip
from bfm.motion.library import MotionLibrary
from bfm.rollout import run_rollout
from bfm.sim.env import EnvConfig, TrackingEnv
from bfm.sim.randomization import RandomizationConfig

BEHAVIOURS = {
    "walk forward": "walk_forward_loop_002__A022",
    "walk backward": "walk_backward_loop_001__A022",
    "left sidestep": "walk_sideway_left_loop_002__A021",
    "right sidestep": "walk_sideway_right_loop_001__A022",
}


def behaviour_library() -> tuple[MotionLibrary, list[str]]:
    from bfm.commands.motions_cmd import resolve_clip
    from bfm.motion.clip import load_clip

    clips = [standing_clip()] + [load_clip(resolve_clip(name)) for name in BEHAVIOURS.values()]
    return MotionLibrary(clips), ["standing", *BEHAVIOURS]


@torch.no_grad()
def collect_latents(policy, seconds: float = 4.0, stride: int = 2) -> tuple[np.ndarray, list[str]]:
    """Latents (M, D) and their behaviour labels, from alive frames of a tracking-mode rollout."""
    library, labels = behaviour_library()
    env_cfg = EnvConfig(num_envs=library.num_clips, randomization=RandomizationConfig.off(),
                        action_anchor=policy.config.env.action_anchor, action_scale=policy.config.env.action_scale)
    env = TrackingEnv(env_cfg, library)
    n = library.num_clips
    env.reset_to(torch.arange(n), torch.arange(n), torch.zeros(n))
    record = run_rollout(policy.model, env, LatentRule(torch.as_tensor(mode_mask("tracking"))), int(seconds / env.dt))
    env.close()
    alive = record.alive[::stride]
    latents = record.latents[::stride]
    points, names = [], []
    for i, label in enumerate(labels):
        keep = alive[:, i]
        points.append(latents[keep, i].numpy())
        names += [label] * int(keep.sum())
    return np.concatenate(points), names


def project(latents: np.ndarray, perplexity: float = 30.0, seed: int = 0) -> np.ndarray:
    from openTSNE import TSNE

    perplexity = min(perplexity, max(2.0, (len(latents) - 1) / 3.0))
    return np.asarray(TSNE(n_components=2, perplexity=perplexity, random_state=seed, n_jobs=1).fit(latents))


def save(points: np.ndarray, labels: list[str], output_dir: str | Path, title: str = "BFM latents (tracking mode)"
         ) -> tuple[Path, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "tsne.json"
    json_path.write_text(json.dumps({"points": [[float(x), float(y)] for x, y in points], "labels": labels}))
    fig, ax = plt.subplots(figsize=(6, 5), dpi=120)
    for label in dict.fromkeys(labels):
        idx = [i for i, lab in enumerate(labels) if lab == label]
        ax.scatter(points[idx, 0], points[idx, 1], s=8, label=label)
    ax.legend(fontsize=8)
    ax.set_title(title)
    ax.set_xticks([])
    ax.set_yticks([])
    png_path = out / "tsne.png"
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)
    return png_path, json_path
