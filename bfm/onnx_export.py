"""Export the deployable part of the BFM (prior + decoder) to ONNX."""

from __future__ import annotations

from pathlib import Path

import torch

from bfm.foundation.cvae import BFMCVAE, DeployableBFM


def export_onnx(model: BFMCVAE, path: str | Path) -> Path:
    """Inputs: proprio (N, P), goal (N, G) (with its rate, (N, 2G), for a model that reads one), mask (N, E)
    as 0/1 floats; output: action (N, 23)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    module = DeployableBFM(model).eval()
    n = 2
    args = (torch.zeros(n, model.proprio_dim), torch.zeros(n, model.goal_width),
            torch.ones(n, model.interface.num_elements))
    torch.onnx.export(
        module, args, str(path), input_names=["proprio", "goal", "mask"], output_names=["action"],
        dynamic_axes={"proprio": {0: "batch"}, "goal": {0: "batch"}, "mask": {0: "batch"}, "action": {0: "batch"}},
        dynamo=False,
    )
    return path
