"""Latency of the BFM's deployable path, ``act(proprio, goal, mask)`` (prior mean, then decoder), on the CPU:
as the studio runs it (``FoldedBFM``: normalisers folded into the first layers), as the training CVAE
computes it (``BFMCVAE.act``), and in ONNX Runtime, timed side by side.

    python benchmarks/bfm_inference.py [--checkpoint checkpoints/bfm/bfm.pt]

Without a checkpoint it times a freshly initialised model of the default config (same shapes, same cost).
Prints median and p99 for batch 1 and batch 256; the deployed path is the folded one.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import tyro

from bfm.foundation.cvae import BFMCVAE, CVAEConfig, FoldedBFM
from bfm.interface import INTERFACE
from bfm.robot import G1
from bfm.sim import observations as obs


def timings(fn, repeats: int) -> np.ndarray:
    for _ in range(20):
        fn()
    out = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - start
    return out * 1000.0


def main(checkpoint: Path | None = None, repeats: int = 500, threads: int = 1) -> None:
    """Median and p99 latency of the BFM's act() for batch 1 and 256, in torch and in ONNX Runtime.

    Args:
        checkpoint: A BFM policy file (default: a fresh model of the default config, same cost).
        repeats: Timed calls per measurement.
        threads: Torch and ONNX Runtime intra-op threads.
    """
    torch.set_num_threads(threads)
    if checkpoint is not None:
        from bfm.foundation.policy import BFMPolicy

        model, label = BFMPolicy.load(checkpoint).model, str(checkpoint)
    else:
        nb, nj = len(G1.tracked_bodies), G1.num_joints
        model = BFMCVAE(25 * obs.real_proprio_frame_dim(nj),
                        obs.privileged_proprio_dim(nb, nj) + obs.privileged_goal_dim(nb, nj), nj, CVAEConfig())
        label = "untrained default config"
    model.eval()
    folded = FoldedBFM(model)
    import onnxruntime as ort

    from bfm.onnx_export import export_onnx

    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(model, Path(tmp) / "bfm.onnx")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        print(f"BFM act() latency, {label}, {threads} thread(s), {repeats} calls")
        print(f"{'batch':>5s} {'deployed p50 ms':>15s} {'p99 ms':>7s} {'CVAE act p50 ms':>15s} {'p99 ms':>7s} "
              f"{'onnx p50 ms':>11s} {'p99 ms':>7s} {'CVAE/deployed':>13s}")
        for batch in (1, 256):
            proprio = torch.randn(batch, model.proprio_dim)
            goal = torch.randn(batch, INTERFACE.goal_dim)
            mask = torch.rand(batch, INTERFACE.num_elements) < 0.5
            feeds = {"proprio": proprio.numpy(), "goal": goal.numpy(), "mask": mask.float().numpy()}
            # interleaved rounds, so that a busy host slows all three alike
            runs: dict[str, list[np.ndarray]] = {"deployed": [], "cvae": [], "onnx": []}
            for _ in range(5):
                runs["deployed"].append(timings(lambda p=proprio, g=goal, m=mask: folded.act(p, g, m), repeats // 5))
                runs["cvae"].append(timings(lambda p=proprio, g=goal, m=mask: model.act(p, g, m), repeats // 5))
                runs["onnx"].append(timings(lambda f=feeds: session.run(None, f), repeats // 5))
            d, t, o = (np.concatenate(runs[k]) for k in ("deployed", "cvae", "onnx"))
            print(f"{batch:5d} {np.median(d):15.3f} {np.percentile(d, 99):7.3f} {np.median(t):15.3f} "
                  f"{np.percentile(t, 99):7.3f} {np.median(o):11.3f} {np.percentile(o, 99):7.3f} "
                  f"{np.median(t) / np.median(d):13.2f}")


if __name__ == "__main__":
    tyro.cli(main)
