"""Which term of the Table II randomisation costs a proxy which clips: the same clips and seeds evaluated
with randomisation off, with each group of terms alone (dynamics: CoM offset, link masses, friction, PD
gains; torque injection; pushes) and with all of it, side by side.

    python scripts/probe_randomization.py checkpoints/proxy/proxy.pt sideway walk_forward --repeats 4

Clips are the training-split clips (or those of --motion-dir) whose names contain any of the given
substrings (all of them when none is given). Each cell: the share of worlds that tracked the clip to its end, and the mean steps
survived. Session 6 ran it on the two sidesteps (the proxy model card).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from bfm.evaluation import evaluate, make_eval_env
from bfm.motion.library import MotionLibrary, split_paths
from bfm.proxy.policy import ProxyPolicy
from bfm.sim.randomization import RandomizationConfig

def settings(trained: RandomizationConfig) -> dict[str, RandomizationConfig | None]:
    """Off, each group of terms alone, all: the ranges are the policy's training ones, as `bfm eval proxy
    --randomize on` uses them (the defaults where it trained without randomisation)."""
    full = trained if trained.enabled else RandomizationConfig()
    return {
        "off": None,
        "dynamics": dataclasses.replace(full, randomize_torque=False, randomize_pushes=False),
        "torque": dataclasses.replace(full, randomize_dynamics=False, randomize_pushes=False),
        "pushes": dataclasses.replace(full, randomize_dynamics=False, randomize_torque=False),
        "all": dataclasses.replace(full, randomize_dynamics=True, randomize_torque=True, randomize_pushes=True),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("clips", nargs="*", help="substrings of clip names (default: every training clip)")
    parser.add_argument("--repeats", type=int, default=4, help="worlds per clip and setting")
    parser.add_argument("--seed", type=int, default=1234)
    parser.add_argument("--motion-dir", type=Path, default=None, help="clips from this folder instead of the training split")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")

    policy = ProxyPolicy.load(args.checkpoint)
    paths = [p for p in split_paths("train", args.motion_dir) if not args.clips or any(k in p.name for k in args.clips)]
    if not paths:
        raise SystemExit(f"no training clip matches {args.clips}")
    library = MotionLibrary.from_files(paths)
    columns = {}
    for name, randomization in settings(policy.config.env.randomization).items():
        on = randomization is not None
        env_config = dataclasses.replace(policy.config.env, randomization=randomization) if on else policy.config.env
        repeats = args.repeats if on else 1  # off is deterministic
        env = make_eval_env(library, env_config, randomize=on, repeats=repeats, seed=args.seed)
        result = evaluate(policy, env, repeats=repeats)
        env.close()
        columns[name] = {c.clip: (c.success, c.steps) for c in result.clips}
        print(f"evaluated: {name}", flush=True)
    width = max(len(n) for n in library.names)
    print(f"\n{'clip':{width}s}  " + "  ".join(f"{n:>14s}" for n in columns))
    for clip in library.names:
        cells = [f"{columns[n][clip][0]:4.2f} {columns[n][clip][1]:6.0f} st" for n in columns]
        print(f"{clip:{width}s}  " + "  ".join(f"{c:>14s}" for c in cells))
    return columns


if __name__ == "__main__":
    main()
