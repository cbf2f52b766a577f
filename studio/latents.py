"""t-SNE of reference behaviours, and where the live session sits on it (paper V.C, latent structure).

With a latent model (the BFM), the features are the prior means μ(s, g) collected while the model tracks
each clip in the tracking mode, as the paper does. Without one, they are the reference goals themselves
(the control interface's full goal along each clip), and the result says so: that map shows how the
behaviours differ in goal space, not what a model has learned.

The live point is placed by its nearest neighbours among the fitted features (the weighted mean of
their 2-D positions), which is cheap enough to do for every view refresh.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import torch

from bfm.interface import INTERFACE
from bfm.motion.library import MotionLibrary
from bfm.sim.env import EnvConfig, TrackingEnv
from bfm.sim.randomization import RandomizationConfig
from bfm.tsne import project


def _goal_features(library: MotionLibrary, seconds: float, stride: int, dt: float):
    feats, labels, times = [], [], []
    for c in range(library.num_clips):
        t = torch.arange(0.0, min(seconds, float(library.duration[c])), dt * stride)
        ref = library.state(torch.full((len(t),), c), t)
        feats.append(INTERFACE.goal_from_reference(ref, ref.root_pos, ref.root_quat).numpy())
        labels += [c] * len(t)
        times += t.tolist()
    return np.concatenate(feats), np.array(labels), np.array(times)


@torch.no_grad()
def _latent_features(library: MotionLibrary, policy, seconds: float, stride: int):
    from studio import control

    n = library.num_clips
    cfg = EnvConfig(num_envs=n, randomization=RandomizationConfig(enabled=False), nthread=1, max_episode_s=1e9)
    env = TrackingEnv(cfg, library)
    env.reset_to(torch.arange(n), torch.arange(n), torch.zeros(n))
    controls = control.Controls()
    feats, labels, times = [], [], []
    for step in range(int(seconds / env.dt)):
        decision = control.decide(env, policy, controls, overrides=False)
        if step % stride == 0:
            feats.append(decision.z.numpy())
            labels.append(np.arange(n))
            times.append(env.times.numpy().copy())
        env.step_targets(decision.targets, auto_reset=False)
        down = torch.nonzero(control.fallen(env)).squeeze(-1)
        if len(down):
            env.reset_to(down, env.clip_ids[down], env.times[down])
    env.close()
    return np.concatenate(feats), np.concatenate(labels), np.concatenate(times)


def tsne_job(ctx, clips: list[str], checkpoint_kind: str | None, checkpoint_path: str | None, seconds: float,
             stride: int, perplexity: float, seed: int) -> dict:
    library = MotionLibrary.from_files(ctx.clip_paths(clips))
    space = "goal"
    if checkpoint_kind is not None:
        from studio.policy import load_policy

        policy = load_policy(checkpoint_kind, checkpoint_path)
        if not policy.is_latent:
            raise ValueError(f"a {checkpoint_kind} checkpoint has no latent space; use a BFM or none")
        ctx.progress(0.1, "rolling out the model to collect latents", force=True)
        features, labels, times = _latent_features(library, policy, seconds, stride)
        space = "latent"
    else:
        features, labels, times = _goal_features(library, seconds, stride, 0.02)
    ctx.log(f"{len(features)} {space} vectors of size {features.shape[1]} from {library.names}")
    ctx.progress(0.4, f"t-SNE of {len(features)} points", force=True)
    points = project(features, perplexity=perplexity, seed=seed)
    np.save(ctx.job_dir / "features.npy", features.astype(np.float32))
    result = {"space": space, "clips": library.names, "labels": labels.tolist(), "times": times.round(3).tolist(),
              "points": points.round(4).tolist(), "checkpoint": checkpoint_path}
    path = ctx.job_dir / "tsne.json"
    path.write_text(json.dumps(result))
    save_figure(result, ctx.job_dir / "tsne.png")
    return {"path": str(path), "figure": str(ctx.job_dir / "tsne.png"), "space": space, "points": len(points)}


def save_figure(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points, labels = np.array(result["points"]), np.array(result["labels"])
    fig, ax = plt.subplots(figsize=(6, 5), dpi=100)
    for c, name in enumerate(result["clips"]):
        sel = labels == c
        ax.scatter(points[sel, 0], points[sel, 1], s=6, label=name)
    ax.set_title(f"t-SNE of {'BFM prior latents' if result['space'] == 'latent' else 'reference goals (no BFM)'}")
    ax.legend(fontsize=6, markerscale=2, loc="best")
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


@functools.lru_cache(maxsize=4)
def load_result(path: str) -> tuple[dict, np.ndarray]:
    result = json.loads(Path(path).read_text())
    return result, np.load(Path(path).with_name("features.npy"))


def place(result: dict, features: np.ndarray, feature: np.ndarray | None, k: int = 8) -> list[float] | None:
    """2-D position of a new feature vector: distance-weighted mean of its k nearest fitted points."""
    if feature is None or feature.shape[-1] != features.shape[1] or not np.all(np.isfinite(feature)):
        return None
    d = np.linalg.norm(features - feature[None], axis=1)
    near = np.argsort(d)[:k]
    w = 1.0 / (d[near] + 1e-6)
    return (np.array(result["points"])[near] * w[:, None]).sum(0).__truediv__(w.sum()).round(4).tolist()


def latest_result(jobs) -> tuple[dict, dict] | None:
    """The newest finished t-SNE job and its result."""
    for job in jobs.list():
        if job["kind"] == "tsne" and job["status"] == "succeeded" and job["result"]:
            path = job["result"]["path"]
            if Path(path).is_file():
                return job, load_result(path)[0]
    return None


def live_view(jobs, session) -> dict:
    """The latest t-SNE with the live session's point on it (the API's and the view's one reading)."""
    found = latest_result(jobs)
    snap = session.snapshot()
    if found is None:
        return {"available": False, "message": "no t-SNE yet: compute one", "live": None,
                "policy_latent": snap["policy"]["latent"]}
    job, result = found
    _, features = load_result(job["result"]["path"])
    if result["space"] == "latent":
        feature = None if snap["latent"] is None else np.array(snap["latent"], dtype=np.float32)
    else:
        feature = session.read(lambda s: s.last_goal.numpy().copy())
    message = ("BFM prior latents" if result["space"] == "latent"
               else "reference goals: no BFM was loaded when this was computed, so this is goal space")
    return {"available": True, "job": job["id"], "space": result["space"], "clips": result["clips"],
            "labels": result["labels"], "points": result["points"], "live": place(result, features, feature),
            "message": message, "policy_latent": snap["policy"]["latent"]}
