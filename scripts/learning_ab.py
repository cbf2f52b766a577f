"""A/B of two proxy PPO recipes by what users wait for: learning per hour of training, and per sample.

From one start (a proxy policy file, e.g. an early snapshot from git history, where learning is steep), each
training seed trains arm A (today's recipe, or A's options) for a fixed training time, then arm B (B's
options) first for as many samples as A took (its equal-samples snapshot) and on to the same training time.
Each of the three end points is scored on the acceptance clips (``bfm.proxy.snapshots``: randomised worlds,
several evaluation seeds, a clip tracked in 3 of 4 worlds counts 0.75); the differences B - A are paired by
training seed, and their mean and standard error over the training seeds say whether the new loop learns
more per hour (equal time) and not less per sample (equal samples).

    git show ff291af:checkpoints/proxy/proxy.pt > start.pt        # an early snapshot (iteration 2600)
    python scripts/learning_ab.py start.pt --minutes 30 --seeds 1 2 3 \\
        --b "--config.ppo.num-learning-epochs 2 --config.ppo.num-mini-batches 8" --output-dir runs/ab

Runs and scores already in --output-dir are reused, so an interrupted A/B resumes (one arm at a time trains;
the machine is the arms', as their timing is what is compared).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

import torch

BFM = [sys.executable, "-m", "bfm.cli"]


def start_wall_time(start: Path) -> float:
    """The training time a run started from ``start`` counts from (its card's, or its learner file's)."""
    from bfm.checkpoints import load_checkpoint
    from bfm.proxy.policy import CHECKPOINT_KIND, LEARNER_KIND, learner_file_for

    card = load_checkpoint(start, (CHECKPOINT_KIND,), "proxy policy").get("card", {})
    learner = learner_file_for(start)
    if learner.exists():
        card = {**card, **load_checkpoint(learner, (LEARNER_KIND,), "proxy learner")}
    return float(card.get("wall_time", 0.0))


def train(start: Path, folder: Path, seed: int, options: list[str], *, seconds: float | None = None,
          until_iteration: int = 1_000_000) -> dict:
    """Train (or resume) one arm's run until its training time (the run's wall_time counter) or iteration
    count; returns its last checkpoint's counters."""
    command = [*BFM, "train", "proxy", "--log-dir", str(folder), "--iterations", "1000000", "--no-progress",
               "--config.run.seed", str(seed), "--config.run.max-iterations", str(until_iteration), *options]
    if (folder / "checkpoints" / "latest.pt").exists():
        command += ["--resume"]  # the run's stored config holds the arm's options
    else:
        command += ["--init-from", str(start)]
        takes = config_paths(options)
        if takes:  # --init-from takes the policy's ppo, env and mining sections unless told otherwise
            command += ["--take", *takes]
    if seconds is not None:
        command += ["--config.run.max-wall-s", str(seconds)]
    print("$", shlex.join(command), flush=True)
    subprocess.run(command, check=True)
    return counters(folder / "checkpoints" / "latest.pt")


def config_paths(options: list[str]) -> list[str]:
    """The dotted config fields that ``--config.*`` options set (``--config.ppo.num-learning-epochs`` ->
    ``ppo.num_learning_epochs``, ``--config.mining.no-enabled`` -> ``mining.enabled``)."""
    paths = []
    for option in options:
        if option.startswith("--config."):
            *section, name = option[len("--config."):].split(".")
            name = name.removeprefix("no-").replace("-", "_")
            paths.append(".".join([*(part.replace("-", "_") for part in section), name]))
    return paths


def counters(checkpoint: Path) -> dict:
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    return {key: state[key] for key in ("iteration", "env_steps", "wall_time")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("start", type=Path, help="proxy policy file both arms start from (--init-from)")
    parser.add_argument("--minutes", type=float, required=True, help="training time of each arm")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3], help="training seeds (the pairs)")
    parser.add_argument("--a", default="", help="arm A's extra `bfm train proxy` options (default: none)")
    parser.add_argument("--b", required=True, help="arm B's extra `bfm train proxy` options")
    parser.add_argument("--common", default="", help="options for both arms (threads, worlds)")
    parser.add_argument("--eval-seeds", type=int, nargs="+", default=[11, 23, 37, 53, 71])
    parser.add_argument("--repeats", type=int, default=4, help="randomised worlds per clip and evaluation seed")
    parser.add_argument("--output-dir", type=Path, required=True)
    args = parser.parse_args()
    if not args.start.exists():
        parser.error(f"no start file {args.start}")

    from bfm.motion.library import MotionLibrary, acceptance_clips
    from bfm.proxy.snapshots import paired_difference, seed_scores

    out = args.output_dir
    out.mkdir(parents=True, exist_ok=True)
    common = shlex.split(args.common)
    library = MotionLibrary.from_split("train")
    accepted = acceptance_clips() & set(library.names)  # the acceptance clips of the train split
    until = start_wall_time(args.start) + 60.0 * args.minutes  # the counter goes on from the start file's
    scores: dict[str, dict[int, float]] = {"A": {}, "B, equal samples": {}, "B, equal time": {}}
    runs = {}
    for seed in args.seeds:
        a = train(args.start, out / f"a_s{seed}", seed, common + shlex.split(args.a), seconds=until)
        equal = out / f"b_s{seed}_equal_samples.pt"
        if not equal.exists():
            train(args.start, out / f"b_s{seed}", seed, common + shlex.split(args.b), until_iteration=a["iteration"])
            shutil.copy(out / f"b_s{seed}" / "checkpoints" / "latest.pt", equal)
        b = train(args.start, out / f"b_s{seed}", seed, common + shlex.split(args.b), seconds=until)
        runs[seed] = {"A": a, "B, equal samples": counters(equal), "B, equal time": b}
        points = {"A": out / f"a_s{seed}" / "checkpoints" / "latest.pt", "B, equal samples": equal,
                  "B, equal time": out / f"b_s{seed}" / "checkpoints" / "latest.pt"}
        for label, checkpoint in points.items():
            folder = out / "scores" / f"s{seed}_{label.replace(', ', '_').replace(' ', '_')}"
            folder.mkdir(parents=True, exist_ok=True)
            per_eval_seed, _ = seed_scores(checkpoint, library, accepted, tuple(args.eval_seeds), args.repeats, folder)
            scores[label][seed] = statistics.fmean(per_eval_seed.values())
        print(f"seed {seed}: " + ", ".join(f"{k} {v[seed]:.2f}" for k, v in scores.items()), flush=True)
    report = {"start": str(args.start), "minutes": args.minutes, "a": args.a, "b": args.b, "common": args.common,
              "accepted_clips": len(accepted), "runs": runs, "scores": scores}
    print(f"\nacceptance clips tracked (of {len(accepted)}), mean over evaluation seeds {args.eval_seeds}:")
    for label, per_seed in scores.items():
        print(f"  {label:18s} " + " ".join(f"s{s}={v:.2f}" for s, v in per_seed.items()))
    for label in ("B, equal time", "B, equal samples"):
        difference, error = paired_difference(scores[label], scores["A"])  # the pairs: training seeds
        report[f"{label} - A"] = {"difference": difference, "standard_error": error}
        print(f"{label} - A: {difference:+.2f} +- {error:.2f} (paired over {len(scores['A'])} training seeds)")
    (out / "ab.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
