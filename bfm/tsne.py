"""t-SNE of the BFM's latents (paper V.C, latent structure), with numbers beside the picture.

Latents (the prior means mu(s, g) the policy acts on) are collected in motion-tracking mode for standing,
walking forward, walking backward and the left and right sidesteps, then projected to 2-D with openTSNE.
The fetched clips have no standing-still take, so "standing" is a clip built from the G1's default pose.

The paper reads "directionality and symmetry" off the picture; ``structure`` measures it, on the latents
themselves and on the 2-D projection (t-SNE keeps neighbourhoods, not distances between clusters, so the
latent numbers are the ones to trust):

- ``silhouette``: the silhouette score of the five behaviour groups (Euclidean): per point (b - a) /
  max(a, b), a its mean distance to its own group, b to the nearest other group, averaged over points.
  1: tight, well separated groups; 0: overlapping; below 0: points nearer another group than their own.
- ``mirror``: whether the left and right sidesteps are mirror images about the forward-backward axis, the
  line through the standing centroid along the direction from the backward to the forward centroid.
  Reflecting x about that line (x -> s + 2((x - s).u)u - (x - s), the 2-D mirror and its D-dimensional
  form, a half-turn about the axis) maps each sidestep group onto the other where they are mirror images.
  ``reflected_nn`` is the mean distance from a reflected point of one sidestep group to its nearest point
  of the other (both ways, averaged); ``plain_nn`` the same without the reflection; ``ratio`` =
  reflected_nn / plain_nn: near 0 mirror images, 1 the reflection no better than none, above 1 worse.
  ``centroid_ratio`` is the same ratio on the group centroids alone.
- ``left_right_separation``: the distance between the left and right centroids over the mean distance of
  their points to their own centroid (1 or less: the centroids lie no farther apart than a cloud's mean
  radius).
- ``opposition``: cosine between the directions from the standing centroid to the forward and to the
  backward centroid, and to the left and to the right one (-1: on opposite sides of standing).

A number that needs a group with no points (a behaviour fell at once) is None (JSON null).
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


GROUPS = ("standing", *BEHAVIOURS)
# What each number of ``structure`` is, written into the JSON beside them (the module doc says more).
DEFINITIONS = {
    "silhouette": "silhouette score of the five behaviour groups, Euclidean: mean over points of (b - a) / max(a, b)",
    "mirror": "u = unit vector from the walk-backward to the walk-forward centroid, s = standing centroid; "
              "reflect(x) = s + 2((x - s).u)u - (x - s); reflected_nn = mean distance from reflected points of "
              "one sidestep group to the nearest point of the other, both ways averaged; plain_nn = the same "
              "unreflected; ratio = reflected_nn / plain_nn (0: mirror images); centroid_ratio = "
              "|reflect(c_right) - c_left| / |c_right - c_left|",
    "left_right_separation": "|c_left - c_right| / mean distance of the sidestep points to their own centroid",
    "opposition": "cosine between (c_A - c_standing) and (c_B - c_standing) for forward/backward and left/right "
                  "(-1: opposite sides of standing)",
    "spaces": "latent: the prior means mu(s, g) themselves; tsne: the 2-D projection (keeps neighbourhoods, not "
              "distances between groups)",
}


def _centroids(x: np.ndarray, labels: np.ndarray) -> dict[str, np.ndarray]:
    return {g: x[labels == g].mean(0) for g in GROUPS if (labels == g).any()}


def _mean_nearest(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over rows of ``a`` of the distance to the nearest row of ``b``."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float(d.min(1).mean())


def silhouette(x: np.ndarray, labels: np.ndarray) -> float | None:
    from sklearn.metrics import silhouette_score

    if not 2 <= len(set(labels.tolist())) < len(labels):
        return None
    return float(silhouette_score(x, labels, metric="euclidean"))


def mirror(x: np.ndarray, labels: np.ndarray) -> dict | None:
    """Left and right sidesteps reflected about the forward-backward axis through standing (module doc)."""
    c = _centroids(x, labels)
    if not {"standing", "walk forward", "walk backward", "left sidestep", "right sidestep"} <= set(c):
        return None
    axis = c["walk forward"] - c["walk backward"]
    if np.linalg.norm(axis) == 0:
        return None
    u, s = axis / np.linalg.norm(axis), c["standing"]

    def reflect(p: np.ndarray) -> np.ndarray:
        return s + 2.0 * ((p - s) @ u)[..., None] * u - (p - s)

    left, right = x[labels == "left sidestep"], x[labels == "right sidestep"]
    reflected = 0.5 * (_mean_nearest(reflect(right), left) + _mean_nearest(reflect(left), right))
    plain = 0.5 * (_mean_nearest(right, left) + _mean_nearest(left, right))
    centroid_plain = float(np.linalg.norm(c["right sidestep"] - c["left sidestep"]))
    centroid_reflected = float(np.linalg.norm(reflect(c["right sidestep"]) - c["left sidestep"]))
    return {"reflected_nn": reflected, "plain_nn": plain, "ratio": reflected / plain if plain > 0 else None,
            "centroid_ratio": centroid_reflected / centroid_plain if centroid_plain > 0 else None}


def left_right_separation(x: np.ndarray, labels: np.ndarray) -> float | None:
    c = _centroids(x, labels)
    if not {"left sidestep", "right sidestep"} <= set(c):
        return None
    spread = np.mean([np.linalg.norm(x[labels == g] - c[g], axis=-1).mean() for g in ("left sidestep",
                                                                                       "right sidestep")])
    gap = float(np.linalg.norm(c["left sidestep"] - c["right sidestep"]))
    return gap / float(spread) if spread > 0 else None


def opposition(x: np.ndarray, labels: np.ndarray) -> dict[str, float | None]:
    c = _centroids(x, labels)

    def cosine(a: str, b: str) -> float | None:
        if not {"standing", a, b} <= set(c):
            return None
        da, db = c[a] - c["standing"], c[b] - c["standing"]
        norm = np.linalg.norm(da) * np.linalg.norm(db)
        return float(da @ db / norm) if norm > 0 else None

    return {"forward_backward": cosine("walk forward", "walk backward"),
            "left_right": cosine("left sidestep", "right sidestep")}


def structure(latents: np.ndarray, points: np.ndarray | None, labels: list[str]) -> dict:
    """The module doc's numbers, on the latents (key ``latent``) and on the 2-D points (key ``tsne``)."""
    labels_arr = np.asarray(labels)
    out = {"counts": {g: int((labels_arr == g).sum()) for g in GROUPS}, "definitions": DEFINITIONS}
    for key, x in (("latent", latents), ("tsne", points)):
        if x is None:
            continue
        x = np.asarray(x, dtype=np.float64)
        out[key] = {"silhouette": silhouette(x, labels_arr), "mirror": mirror(x, labels_arr),
                    "left_right_separation": left_right_separation(x, labels_arr),
                    "opposition": opposition(x, labels_arr)}
    return out


def _fmt(value: float | None, spec: str = ".2f") -> str:
    return "n/a" if value is None else format(value, spec)


def summary_lines(numbers: dict) -> list[str]:
    """One line per measure, latent value first, then the 2-D projection's."""
    spaces = [k for k in ("latent", "tsne") if k in numbers]

    def row(name: str, get) -> str:
        return f"{name}: " + ", ".join(f"{_fmt(get(numbers[k]))} ({'2-D' if k == 'tsne' else k})" for k in spaces)

    def mirror_part(key: str):
        return lambda n: None if n["mirror"] is None else n["mirror"][key]

    return [row("silhouette of the 5 groups", lambda n: n["silhouette"]),
            row("left/right mirror ratio (0 = mirror images)", mirror_part("ratio")),
            row("left/right centroid mirror ratio", mirror_part("centroid_ratio")),
            row("left-right centroid gap / spread", lambda n: n["left_right_separation"]),
            row("cos(forward, backward) about standing", lambda n: n["opposition"]["forward_backward"]),
            row("cos(left, right) about standing", lambda n: n["opposition"]["left_right"])]


def save(points: np.ndarray, labels: list[str], output_dir: str | Path, title: str = "BFM latents (tracking mode)",
         numbers: dict | None = None) -> tuple[Path, Path]:
    """tsne.png and tsne.json (points, labels and, when given, ``structure``'s numbers under ``structure``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "tsne.json"
    data = {"points": [[float(x), float(y)] for x, y in points], "labels": labels}
    if numbers is not None:
        data["structure"] = numbers
    json_path.write_text(json.dumps(data))
    fig, ax = plt.subplots(figsize=(6.4, 6.2) if numbers else (6, 5), dpi=120)
    for label in dict.fromkeys(labels):
        idx = [i for i, lab in enumerate(labels) if lab == label]
        ax.scatter(points[idx, 0], points[idx, 1], s=8, label=label)
    ax.legend(fontsize=8)
    ax.set_title(title)
    ax.set_xticks([])
    ax.set_yticks([])
    if numbers is not None:
        fig.text(0.02, 0.01, "\n".join(summary_lines(numbers)), fontsize=7, family="monospace", va="bottom")
    png_path = out / "tsne.png"
    fig.tight_layout(rect=(0, 0.15, 1, 1) if numbers else None)
    fig.savefig(png_path)
    plt.close(fig)
    return png_path, json_path
