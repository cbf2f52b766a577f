"""Capability probe for the proxy: continue a training checkpoint (actor, critic, Adam state, curriculum
and termination distance) on a subset of the training clips only, with the same recipe, and let its mining
evaluations (every 25 iterations, randomisation on) show whether those clips become trackable.

    python scripts/probe_clip_subset.py RUN/checkpoints/model_007300.pt OUT_DIR 600 walk_backward walk_forward

Clips are the training-split clips whose names contain any of the given substrings. Session 4 ran it from
iteration 7300 on the backward clips and on walk_forward + walk_backward (MODEL_CARD of the proxy).
Then `bfm eval proxy OUT_DIR/checkpoints/latest.pt --split train` shows what the focus cost elsewhere.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from bfm.checkpoints import load_checkpoint
from bfm.configs import from_dict
from bfm.motion.library import MotionLibrary, split_paths
from bfm.proxy.config import ProxyTrainConfig
from bfm.proxy.policy import CHECKPOINT_KIND
from bfm.proxy.trainer import ProxyTrainer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("iterations", type=int)
    parser.add_argument("clips", nargs="+", help="substrings of clip names")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 when a run shares the cores)")
    args = parser.parse_args()

    state = load_checkpoint(args.checkpoint, (CHECKPOINT_KIND + ".train",), "proxy training")
    config = from_dict(ProxyTrainConfig, state["config"])
    config = dataclasses.replace(config, torch_threads=args.threads, update_threads=args.threads,
                                 # the probe trains the chosen clips, so the run's carried filters do not apply
                                 mining=dataclasses.replace(config.mining, interval=25, carried_filters=()))
    paths = [p for p in split_paths(config.split) if any(k in p.name for k in args.clips)]
    if not paths:
        raise SystemExit(f"no {config.split} clip matches {args.clips}")
    # mirrors of clips outside the subset stay out with their originals
    names = {p.stem for p in paths}
    mirrors = (config.mirror_clips if config.mirror_clips == ("all",)
               else tuple(c for c in config.mirror_clips if c in names))
    config = dataclasses.replace(config, mirror_clips=mirrors)
    trainer = ProxyTrainer(config, args.out_dir, library=MotionLibrary.from_files(paths))
    trainer.restore_learner(state)
    print(f"probe from {args.checkpoint} (iteration {state['iteration']}) on {trainer.library.names}", flush=True)
    trainer.train(args.iterations, progress=False)


if __name__ == "__main__":
    main()
