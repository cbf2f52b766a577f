"""The numbers beside the t-SNE picture: silhouette, left-right mirror, separation and opposition, on
point sets built so the answer is known, and the command on a tiny BFM."""

import json

import numpy as np
import pytest
import torch

from bfm import tsne
from bfm.foundation.config import BFMTrainConfig
from bfm.foundation.cvae import BFMCVAE, CVAEConfig
from bfm.foundation.policy import BFMPolicy

TINY = CVAEConfig(latent_dim=8, prior_hidden=(32,), encoder_hidden=(32,), decoder_hidden=(32,))
CENTRES = {"standing": (0.0, 0.0), "walk forward": (0.0, 4.0), "walk backward": (0.0, -4.0),
           "left sidestep": (-4.0, 1.0)}


def groups(dim: int = 2, n: int = 30, noise: float = 0.3, right: str | np.ndarray = "mirror", seed: int = 0):
    """Gaussian blobs about ``CENTRES`` in ``dim`` dimensions. Standing, forward and backward are symmetric
    about the y axis (each is its points and their mirror images), so the forward-backward axis through
    standing is the y axis; the right sidestep is the left one's mirror image (``"mirror"``: y kept, every
    other coordinate negated) or the left one shifted by a vector."""
    rng = np.random.default_rng(seed)
    flip = -np.ones(dim)
    flip[1] = 1.0
    points, labels = [], []
    for name, centre in CENTRES.items():
        c = np.zeros(dim)
        c[:2] = centre
        half = rng.normal(0, noise, (n // 2, dim))
        points.append(c + (np.concatenate([half, half * flip]) if name != "left sidestep" else
                           rng.normal(0, noise, (n, dim))))
        labels += [name] * n
    left = points[-1]
    points.append(left * flip if isinstance(right, str) else left + right)
    labels += ["right sidestep"] * n
    return np.concatenate(points), labels


def test_mirrored_sidesteps_score_near_zero_and_shifted_ones_do_not():
    points, labels = groups()
    numbers = tsne.structure(points, points, labels)
    assert numbers["counts"] == {g: 30 for g in tsne.GROUPS} and "mirror" in numbers["definitions"]
    two_d = numbers["tsne"]
    assert two_d == numbers["latent"]  # the same points give the same numbers in both spaces
    assert two_d["mirror"]["ratio"] == pytest.approx(0.0, abs=1e-9)
    assert two_d["mirror"]["centroid_ratio"] == pytest.approx(0.0, abs=1e-9)
    assert two_d["silhouette"] > 0.7 and two_d["left_right_separation"] > 10
    assert two_d["opposition"]["forward_backward"] == pytest.approx(-1.0, abs=0.02)
    assert two_d["opposition"]["left_right"] == pytest.approx(-15 / 17, abs=0.02)  # (-4, 1) against (4, 1)
    # the right sidestep beside the left one, the same shape, not mirrored: the reflection does not help
    points, labels = groups(right=np.array([0.0, 1.5]))
    moved = tsne.structure(points, None, labels)
    assert "tsne" not in moved and moved["latent"]["mirror"]["ratio"] > 3
    assert moved["latent"]["left_right_separation"] < two_d["left_right_separation"]
    assert moved["latent"]["opposition"]["left_right"] > 0.9  # both on the same side of standing


def test_the_mirror_is_a_half_turn_about_the_axis_in_higher_dimensions():
    points, labels = groups(dim=6)
    left, right = (np.asarray(labels) == name for name in ("left sidestep", "right sidestep"))
    points[left, 2] += 3.0  # the left sidestep also away from standing along a third axis
    half_turn = np.array([-1.0, 1.0, -1.0, -1.0, -1.0, -1.0])  # about the y axis: y kept, the rest negated
    points[right] = points[left] * half_turn
    assert tsne.structure(points, None, labels)["latent"]["mirror"]["ratio"] == pytest.approx(0.0, abs=1e-9)
    # a mirror in the first two coordinates only leaves the third axis's offset where it was: no mirror image
    points[right] = points[left] * np.array([-1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    assert tsne.structure(points, None, labels)["latent"]["mirror"]["ratio"] > 0.5


def test_silhouette_matches_its_definition():
    points, labels = groups(n=12, noise=1.5, seed=3)
    labels = np.asarray(labels)
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    scores = []
    for i, own in enumerate(labels):
        same = (labels == own) & (np.arange(len(labels)) != i)
        a = d[i, same].mean()
        b = min(d[i, labels == other].mean() for other in set(labels) - {own})
        scores.append((b - a) / max(a, b))
    assert tsne.silhouette(points, labels) == pytest.approx(np.mean(scores))
    shuffled = np.random.default_rng(0).permutation(labels)
    assert tsne.silhouette(points, shuffled) < 0.05 < tsne.silhouette(points, labels)


def test_numbers_are_none_where_a_group_has_no_points():
    points, labels = groups()
    keep = np.asarray(labels) != "walk backward"
    numbers = tsne.structure(points[keep], None, list(np.asarray(labels)[keep]))
    assert numbers["counts"]["walk backward"] == 0
    latent = numbers["latent"]
    assert latent["mirror"] is None and latent["opposition"]["forward_backward"] is None
    assert latent["silhouette"] is not None and latent["left_right_separation"] is not None
    assert tsne.structure(points[:5], None, labels[:5])["latent"]["silhouette"] is None  # one group only
    assert "n/a" in "".join(tsne.summary_lines(numbers))


def test_save_writes_the_numbers_into_the_json_and_the_figure(tmp_path):
    points, labels = groups()
    numbers = tsne.structure(points, points, labels)
    png, js = tsne.save(points, labels, tmp_path, numbers=numbers)
    data = json.loads(js.read_text())
    assert data["structure"]["tsne"]["mirror"]["ratio"] == pytest.approx(0.0, abs=1e-9)
    assert len(data["points"]) == len(data["labels"]) == len(labels) and png.stat().st_size > 1000
    lines = tsne.summary_lines(numbers)
    assert lines[0].startswith("silhouette") and "(latent)" in lines[0] and "(2-D)" in lines[0]


def test_tsne_command_prints_and_writes_the_structure(tmp_path, capsys, assets):
    from bfm.commands.report_cmd import tsne as tsne_command

    torch.manual_seed(0)
    model = BFMCVAE(25 * 75, 1104, 23, TINY)
    for p in model.parameters():  # a latent that depends on the goal, so the behaviours differ
        torch.nn.init.normal_(p, std=0.05)
    checkpoint = BFMPolicy(model, BFMTrainConfig(cvae=TINY)).save(tmp_path / "bfm.pt")
    assert tsne_command(checkpoint=checkpoint, output=tmp_path / "out", seconds=0.4, perplexity=5) == 0
    data = json.loads((tmp_path / "out" / "tsne.json").read_text())
    numbers = data["structure"]
    assert sum(numbers["counts"].values()) == len(data["labels"])
    assert set(numbers) >= {"latent", "tsne", "definitions"}
    silhouette = numbers["latent"]["silhouette"]
    assert silhouette is None or -1 <= silhouette <= 1
    printed = capsys.readouterr().out
    assert "silhouette of the 5 groups" in printed and "mirror ratio" in printed
